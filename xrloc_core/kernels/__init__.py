"""Private numba kernels (``_name``) of the likelihood, the particle filter and the grid search.

Kernels never validate or raise; the public wrappers in :mod:`xrloc_core.likelihood`,
:mod:`xrloc_core.filter` and :mod:`xrloc_core.grid` check dtypes, shapes and contiguity. Every kernel
is compiled with ``cache=True`` (set a writable ``NUMBA_CACHE_DIR`` for a service user) and
``nogil=True`` (filters of different tags run in parallel threads). :mod:`.reference` is the same
filter step in plain numpy, for tests and ``xrloc bench core``.
"""
