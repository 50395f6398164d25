"""Examples of plugging a mapper of one's own into the harness (``examples.mymapper``)."""
