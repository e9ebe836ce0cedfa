"""Contracts shared by every stage: topic names, frame conventions, table schemas, message builders.

Nothing here imports torch; it is safe to import from ``pipeline/``.
"""
