"""The shipped MAFNet weights (mafnet.pt) and their model card (README.md); a package so that
setuptools ships the files as package data."""
