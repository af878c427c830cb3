"""Structure backend modules that fail in the ways `cosim check` must report in one line
(tests/coupling/test_check.py): named in a case as python:tests.coupling.bad_backends.X:Y."""
