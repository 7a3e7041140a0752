"""Dask for hnf: a local cluster or an existing scheduler (:mod:`.cluster`), blocks of queries as
tasks streamed back in order (:mod:`.tasks`), and ``hnf batch`` (:mod:`.batch`).

Nothing here imports dask at import time; the functions do, when called.
"""
