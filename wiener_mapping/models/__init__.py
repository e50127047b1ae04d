"""Seabed map models: the Fourier basis and its prior, and the moments of its features under Gaussian positions (DBS)."""
