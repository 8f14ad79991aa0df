"""offpolicy's wiring, and its Python API: ``from pipeline import train, evaluate, load_policy``.

The API's names are imported on first use, so that ``import pipeline`` and the command line's
help stay quick.
"""

__all__ = ["evaluate", "export_policy", "load_policy", "train"]


def __getattr__(name: str):
    if name in __all__:
        from pipeline import api

        return getattr(api, name)
    raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
