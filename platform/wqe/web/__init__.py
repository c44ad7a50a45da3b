"""The dashboard: FastAPI app, typed API models."""
