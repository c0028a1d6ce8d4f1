"""Progress bars for anything that takes more than a few seconds (tqdm, on stderr)."""
from tqdm import tqdm


def progress(iterable, desc=None, total=None, enabled=True):
    return tqdm(iterable, desc=desc, total=total, disable=not enabled, leave=False, file=None)
