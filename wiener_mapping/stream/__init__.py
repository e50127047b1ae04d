"""The online pipeline on stamped streams: input checks, pairing, integration, the filter, the refine window."""
