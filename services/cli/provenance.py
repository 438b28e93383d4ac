"""Provenance of results for the command line (the record is built in :mod:`shared.provenance`)."""

from shared.provenance import git_revision, provenance, versions

__all__ = ["git_revision", "provenance", "versions"]
