"""Client for the Primitex service (httpx only; the API arrives with the client issue)."""

__version__ = "0.1.0"
__all__ = ["__version__"]
