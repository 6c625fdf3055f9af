"""The shipped MAFNet weights (mafnet.pt), their model card (README.md) and history (HISTORY.md); a package so that
setuptools ships the files as package data."""
