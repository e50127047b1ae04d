"""Applications built from the layers: the ``wiener-mapping`` command line."""
