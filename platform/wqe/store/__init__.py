"""Persistence: SQLAlchemy models and the engine/migration helpers."""
