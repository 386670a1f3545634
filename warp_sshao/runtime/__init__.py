"""Running kernels on the host: the CPU thread pool and pixel lanes (``parallel``) and the pool of
released buffers (``buffers``).
"""
