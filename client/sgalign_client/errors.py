"""One readable line for any error a CLI user can cause."""

from __future__ import annotations


def describe(exc: BaseException) -> str:
    try:
        import grpc

        if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
            return f"{exc.code().name}: {exc.details()}"
    except ImportError:  # pragma: no cover
        pass
    if isinstance(exc, FileNotFoundError):
        return f"no such file: {exc.filename}"
    return str(exc) or type(exc).__name__
