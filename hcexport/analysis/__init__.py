"""Analyses of a policy that more than one command uses (ARCHITECTURE.md: between reference and formats)."""
