"""Data shipped with the service: the paper's scenarios (``paper.json``, Tables 1 to 5)."""
