"""Convert IntersectionZoo's NeuralMOVES surrogates (torch ``state_dict`` files) into one compressed ``.npz``.

IntersectionZoo (MIT licence) ships 88 surrogates of the US EPA MOVES model as
``{gas,diesel}/{model year}_{MOVES source type}.pt``, each the ``state_dict`` of a 5 → 32 → 1 MLP
(``layer1.weight`` 32×5, ``layer1.bias`` 32, ``layer2.weight`` 1×32, ``layer2.bias`` 1). This script
stacks them into arrays so that the package needs neither torch nor 88 files at run time:

- ``fuel`` (G,) str, ``model_year`` (G,) int, ``source_type`` (G,) int: the key of each network;
- ``layer1_weight`` (G, 32, 5), ``layer1_bias`` (G, 32), ``layer2_weight`` (G, 32), ``layer2_bias`` (G,):
  the weights, float32 exactly as stored (``layer2.weight`` squeezed from 1×32);
- ``source``: one line naming where they come from.

Run once (torch needed), from a folder or the ``.tar.xz`` archive holding ``gas/`` and ``diesel/``:

    python tools/convert_neuralmoves.py intersectionzoo-neuralmoves.tar.xz \
        --out mrmel_sb3/ecodriving/data/neuralmoves/neuralmoves.npz

The script re-reads the written file and checks that every array equals its ``.pt`` source bit for bit.
Copy the archive's ``LICENSE`` beside the output (the MIT licence requires it to travel with the weights).
"""

from __future__ import annotations

import argparse
import re
import tarfile
import tempfile
from pathlib import Path

import numpy as np

_NAME = re.compile(r"^(?P<fuel>gas|diesel)/(?P<year>\d{4})_(?P<type>\d{2})\.pt$")


def _find_root(folder: Path) -> Path:
    """The folder holding ``gas/`` and ``diesel/`` (the archive nests them one level down)."""
    for candidate in [folder, *sorted(p for p in folder.rglob("*") if p.is_dir())]:
        if (candidate / "gas").is_dir() and (candidate / "diesel").is_dir():
            return candidate
    raise ValueError(f"{folder}: no folder with gas/ and diesel/ subfolders found")


def read_state_dicts(root: Path) -> dict[tuple[str, int, int], dict[str, np.ndarray]]:
    """Every surrogate under ``root`` as numpy arrays, keyed by (fuel, model year, source type).

    :param root: folder with ``gas/`` and ``diesel/``
    """
    import torch

    nets: dict[tuple[str, int, int], dict[str, np.ndarray]] = {}
    for path in sorted(root.glob("*/*.pt")):
        m = _NAME.match(path.relative_to(root).as_posix())
        if m is None:
            raise ValueError(f"{path}: unexpected file name; expected {{gas,diesel}}/<year>_<type>.pt")
        state = torch.load(path, map_location="cpu", weights_only=True)
        arrays = {k: v.detach().cpu().numpy() for k, v in state.items()}
        shapes = {k: v.shape for k, v in arrays.items()}
        expected = {"layer1.weight": (32, 5), "layer1.bias": (32,), "layer2.weight": (1, 32), "layer2.bias": (1,)}
        if shapes != expected:
            raise ValueError(f"{path}: state_dict shapes {shapes}; expected {expected}")
        nets[(m["fuel"], int(m["year"]), int(m["type"]))] = arrays
    if not nets:
        raise ValueError(f"{root}: no .pt files found")
    return nets


def convert(source: Path, out: Path, note: str) -> int:
    """Write the ``.npz`` and verify it; returns the number of networks.

    :param source: folder or ``.tar.xz`` archive
    :param out: output ``.npz``
    :param note: the ``source`` line stored in the file
    """
    with tempfile.TemporaryDirectory() as tmp:
        if source.is_file():
            with tarfile.open(source) as tar:
                tar.extractall(tmp, filter="data")
            root = _find_root(Path(tmp))
        else:
            root = _find_root(source)
        nets = read_state_dicts(root)
    keys = sorted(nets)
    stacked = {
        "fuel": np.array([k[0] for k in keys]),
        "model_year": np.array([k[1] for k in keys], dtype=np.int64),
        "source_type": np.array([k[2] for k in keys], dtype=np.int64),
        "layer1_weight": np.stack([nets[k]["layer1.weight"] for k in keys]),
        "layer1_bias": np.stack([nets[k]["layer1.bias"] for k in keys]),
        "layer2_weight": np.stack([nets[k]["layer2.weight"][0] for k in keys]),
        "layer2_bias": np.stack([nets[k]["layer2.bias"][0] for k in keys]),
        "source": np.array(note),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **stacked)
    with np.load(out, allow_pickle=False) as data:
        for i, k in enumerate(keys):
            assert (data["layer1_weight"][i] == nets[k]["layer1.weight"]).all()
            assert (data["layer1_bias"][i] == nets[k]["layer1.bias"]).all()
            assert (data["layer2_weight"][i] == nets[k]["layer2.weight"][0]).all()
            assert data["layer2_bias"][i] == nets[k]["layer2.bias"][0]
    return len(keys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="folder or .tar.xz with gas/ and diesel/ state_dict files")
    parser.add_argument("--out", type=Path, default=Path("mrmel_sb3/ecodriving/data/neuralmoves/neuralmoves.npz"))
    parser.add_argument(
        "--note",
        default="IntersectionZoo (github.com/mit-wu-lab/IntersectionZoo, MIT), resources/fuel_models "
        "at commit 912d10262cad8ce100d6582459d138e3b34efa4b",
        help="source line stored in the file",
    )
    args = parser.parse_args()
    n = convert(args.source, args.out, args.note)
    print(f"wrote {args.out} ({n} networks, {args.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
