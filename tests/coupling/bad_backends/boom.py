"""A backend module that fails while it is imported (not with an ImportError)."""
raise RuntimeError("boom")
