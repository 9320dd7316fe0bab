"""File input and output: FITS frames (``fits``)."""
