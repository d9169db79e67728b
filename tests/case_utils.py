"""Small helpers several test modules share: HDF5Data sources for tiny solver cases, and the
geometry of a conv/pool layer for comparing net topologies."""
from __future__ import annotations

from pathlib import Path

import h5py


def write_hdf5_sources(folder: Path, splits: dict) -> None:
    """``splits``: name -> (data, label); writes ``<name>.h5`` and the ``<name>_list.txt`` an
    HDF5Data layer's ``source`` names."""
    for name, (data, label) in splits.items():
        with h5py.File(folder / f"{name}.h5", "w") as f:
            f["data"], f["label"] = data, label
        (folder / f"{name}_list.txt").write_text(f"{name}.h5\n")


def layer_geometry(lp) -> tuple:
    """(num_output, kernel, stride, pad) of a Convolution, (pool, kernel, stride, pad) of a
    Pooling LayerParameter, () for any other layer."""
    if lp.type == "Convolution":
        c = lp.convolution_param
        return (c.num_output, c.kernel_size[0], c.stride[0] if len(c.stride) else 1,
                c.pad[0] if len(c.pad) else 0)
    if lp.type == "Pooling":
        p = lp.pooling_param
        return (p.pool, p.kernel_size, p.stride, p.pad)
    return ()
