"""warp_sshao: Screen Space Spherical Harmonics Occlusion in NVIDIA Warp."""
__version__ = "0.1.0"
