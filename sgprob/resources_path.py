"""Where the files that sgprob's own code generated (``data/`` in the repository) are found.

They ship inside the installed package as ``sgprob.resources`` (pyproject maps it onto ``data/``);
in a source checkout that is not installed they are read from ``data/`` directly.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_SOURCE_DATA = Path(__file__).resolve().parent.parent / "data"


def resource_path(name: str) -> Path:
    """Path of the generated resource ``name`` (e.g. ``"cmu_manifest.json"``)."""
    try:
        packaged = Path(str(resources.files("sgprob.resources") / name))
    except ModuleNotFoundError:
        packaged = None
    if packaged is not None and packaged.is_file():
        return packaged
    return _SOURCE_DATA / name
