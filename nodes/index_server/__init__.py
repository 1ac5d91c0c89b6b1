"""Index server: the feature database on disk, exact and fast kNN, the service and shards.

The pure core (no ZeroMQ), used by the node and by ``torquematch db`` / ``bench knn``::

    from nodes.index_server.database import open_database
    from nodes.index_server.core import IndexCore, Shard
    db = open_database("DB")                  # memory-mapped, no pickle
    core = IndexCore(db, mode="exact")        # or "fast" (faiss HNSW), shard=Shard(0, 2)
    core.index("T30").query(core.scale("T30", raw), 16, exclude_subjects=[3])
    # -> distances (N, 16) float32, global rows (N, 16) int64

Modules: `database` (folder layout, scaling, atomic write), `index` (kd-tree and HNSW,
exclusions, brute-force reference, recall), `core` (requests -> replies, shards), `node`
(the process). The client the matcher uses is `protocol.index_client`.
"""
