"""The solver service (`python -m services.solver --help`)."""
