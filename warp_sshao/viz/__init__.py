"""Looking at results: the 3D inspector (``inspect``), side-by-side comparisons (``compare``) and
orbit animations (``animate``).
"""
