"""The result store: run folders (``runs.py``) and episode files (``episodes.py``)."""
