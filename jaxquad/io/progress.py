"""Progress bars: tqdm's notebook widget where ipywidgets is installed, its text bar elsewhere.

`tqdm.auto` picks the widget inside Jupyter and, without ipywidgets, warns "IProgress not
found" into the notebook before falling back to the text bar; this picks the text bar quietly.
"""

from __future__ import annotations

import importlib.util
from typing import Any


def progress_bar(*args: Any, **kwargs: Any):
    """A tqdm bar (same arguments as `tqdm.tqdm`)."""
    if importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.auto import tqdm
    else:
        from tqdm.std import tqdm
    return tqdm(*args, **kwargs)
