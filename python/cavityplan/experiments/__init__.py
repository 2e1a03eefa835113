"""Experiments that reproduce and extend the paper (Table I, Table II, stress protocols)."""
