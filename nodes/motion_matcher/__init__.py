"""Motion matcher: the pure core of the paper's retrieval (temporal alignment by
subsequence DTW, lower-bound pruning, CCA spatial alignment, the distance S), shared by the
live node and the offline tools.

Modules: `dtw` (subsequence DTW, kernel and reference).
"""

from .dtw import Alignment, subsequence_dtw, subsequence_dtw_reference

__all__ = ["Alignment", "subsequence_dtw", "subsequence_dtw_reference"]
