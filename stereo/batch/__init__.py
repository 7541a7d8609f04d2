"""Many runs at once: ``stereo batch`` (many pairs) and ``stereo tune`` (many
configs), through one executor (local processes or Dask).

:mod:`stereo.batch.executor` runs jobs in parallel, :mod:`stereo.batch.jobs`
is what one job does (run a pair, score it), :mod:`stereo.batch.batch` the
resumable batch and its records, :mod:`stereo.batch.space` the search space
of a tuning run and :mod:`stereo.batch.tune` the search, its objective and
its leaderboard.
"""

from stereo.batch.batch import BatchResult, Progress, find_pairs, run_batch
from stereo.batch.executor import open_executor

__all__ = ["BatchResult", "Progress", "find_pairs", "open_executor", "run_batch"]
