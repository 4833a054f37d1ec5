"""Pure-torch implementations of every op: the oracle of the tests and the CPU fallback."""
