"""The ``warp-sshao`` command: ``main`` dispatches to one module per command; ``options`` holds what
the commands share.
"""
