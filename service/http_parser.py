"""Which HTTP parser uvicorn runs, for `serve`, its shards and its ingress alike."""


def http_parser():
    """uvicorn's C parser (httptools, a dependency) where it is installed, else its pure-Python h11."""
    try:
        import httptools  # noqa: F401
    except ImportError:
        return "h11"
    return "httptools"
