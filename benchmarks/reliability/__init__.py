"""The reliability catalogue: bad inputs, injected faults, determinism (docs/reliability.md)."""
