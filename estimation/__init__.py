"""Production data (speech acoustics, EMG, F0) -> face principal components and head poses.

Light to import: no heavy dependencies at package import time.
"""
