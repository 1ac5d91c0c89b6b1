# The index service split over two shards: each server holds every other motion of the
# database and answers /index/knn and /index/segment on its own endpoint; the client
# (protocol.index_client.IndexClient) queries both and merges their answers exactly.
#
#   torquematch db build $TORQUEMATCH_DATA -o /tmp/db
#   torquematch launch launch/sharded.launch.yaml db:=/tmp/db
#
# A shard that dies is restarted (respawn); until it is back, the client's calls fail with
# an error naming it.
launch:
- arg:
    name: db
    description: the database folder (torquematch db build)
- arg:
    name: endpoint_0
    default: tcp://127.0.0.1:5570
    description: where shard 0 answers
- arg:
    name: endpoint_1
    default: tcp://127.0.0.1:5571
    description: where shard 1 answers
- arg:
    name: mode
    default: exact
    description: exact (equals brute force) or fast (approximate above 5 dimensions)
- arg:
    name: sets
    default: ""
    description: comma-separated feature sets to serve (empty serves all nine)
- node:
    exec: index_server
    name: index_0
    respawn: true
    respawn_delay: "0.5"
    param:
    - {name: db, value: $(var db)}
    - {name: shard, value: 0/2}
    - {name: endpoint, value: $(var endpoint_0)}
    - {name: mode, value: $(var mode)}
    - {name: sets, value: $(var sets)}
- node:
    exec: index_server
    name: index_1
    respawn: true
    respawn_delay: "0.5"
    param:
    - {name: db, value: $(var db)}
    - {name: shard, value: 1/2}
    - {name: endpoint, value: $(var endpoint_1)}
    - {name: mode, value: $(var mode)}
    - {name: sets, value: $(var sets)}
