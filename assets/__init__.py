"""Data shipped with visplan: the bundled scenarios (``scenarios/*.json``)."""
