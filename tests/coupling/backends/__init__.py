"""Structure backends that misbehave on purpose, for the fault tests (`python:` backends)."""
