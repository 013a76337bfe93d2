"""Real intersection datasets shipped with the package, loaded by name.

The whole public Salt Lake City dataset of IntersectionZoo (282 real signalised intersections, MIT
licence, see ``data/intersectionzoo-LICENSE`` and ``data/intersectionzoo-salt-lake-city.SOURCE``) is package
data as one compressed archive (1.4 MB). :func:`dataset_path` extracts it once into the builder's cache
directory (``$MRMEL_SB3_CACHE/datasets`` or ``~/.cache/mrmel-sb3/datasets``) and returns the city folder,
which :func:`~mrmel_sb3.ecodriving.intersectionzoo.load_intersectionzoo` reads like any IntersectionZoo
folder:

.. code-block:: python

    from mrmel_sb3.ecodriving.scenarios import ScenarioSet

    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city", penetration=0.3)  # one task per approach
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

from mrmel_sb3.ecodriving.builder import default_cache_dir

#: Built-in datasets: name -> archive in ``mrmel_sb3/ecodriving/data``.
DATASETS: dict[str, str] = {"salt-lake-city": "intersectionzoo-salt-lake-city.tar.xz"}
DATA_DIR = Path(__file__).resolve().parent / "data"


def is_dataset_name(value: object) -> bool:
    """Whether ``value`` names a built-in dataset (rather than a folder).

    :param value: a name or a path
    """
    return isinstance(value, str) and value in DATASETS


def _archive_digest(archive: Path) -> str:
    h = hashlib.sha256()
    with archive.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def dataset_path(name: str, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """City folder of a built-in dataset, extracted on first use.

    Extraction goes to a temporary folder that is renamed into place, so concurrent processes never see
    a half-written dataset; the folder name carries the archive's digest, so a package update re-extracts.

    :param name: dataset name, one of :data:`DATASETS`
    :param cache_dir: cache directory (default: the builder's, ``$MRMEL_SB3_CACHE`` or ``~/.cache/mrmel-sb3``)
    :return: the city folder (intersection subfolders, ``summary.csv``, ``LICENSE``)
    :raises ValueError: when the name is unknown
    """
    if name not in DATASETS:
        raise ValueError(f"dataset={name!r} is unknown; built-in datasets: {', '.join(DATASETS)} (or give a folder)")
    archive = DATA_DIR / DATASETS[name]
    root = (Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()) / "datasets"
    target = root / f"{name}-{_archive_digest(archive)}"
    if (target / "summary.csv").is_file():
        return target
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{name}-"))
    try:
        with tarfile.open(archive, "r:xz") as tar:
            tar.extractall(tmp, filter="data")  # "data": no absolute paths, links or devices
        inner = [p for p in tmp.iterdir() if p.is_dir()]
        source = inner[0] if len(inner) == 1 and not (tmp / "summary.csv").is_file() else tmp
        try:
            os.replace(source, target)
        except OSError:  # another process put it in place first
            if not (target / "summary.csv").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target
