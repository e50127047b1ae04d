"""The online pipeline on stamped streams: input checks, pairing, integration, the filter, the
refine window, statistics. :mod:`wiener_mapping.stream.mapper` composes the parts and gives the
overview of where each policy lives."""
