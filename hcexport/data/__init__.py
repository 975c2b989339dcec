"""Package data: the Jinja templates and the hand-written C runtime (mapped from the repo top level)."""
