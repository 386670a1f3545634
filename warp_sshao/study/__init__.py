"""Measuring the methods: the validation study (``validate``), image metrics (``metrics``), timing
(``bench``, ``probes``) and the peer renderers it is compared with (``peers``).
"""
