"""Measuring the methods: the validation study (``validate``; its task graph on Dask, ``cluster``; its
results store, ``store``; held-out tuning, ``tune``), image metrics (``metrics``), timing (``bench``,
``probes``) and the peer renderers it is compared with (``peers``).
"""
