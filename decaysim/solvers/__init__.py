"""Solvers: each ``Solver(body, *, params)`` advances a shared ``BodyState`` with ``step(state, dt)``."""
