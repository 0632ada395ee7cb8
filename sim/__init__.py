"""Numba-kernel molecular dynamics of inelastic soft disks flowing down a rough chute.

Layers: `sim.kernels` (pure Numba functions over arrays) <- `sim.engine` (state, buffers,
variant choice, failures) <- `sim.simulation` (protocol, samplers, dataset) <- `sim.cli`.
"""

from importlib.metadata import PackageNotFoundError, version

import datasets as _datasets

if not getattr(_datasets, "__chute_contract__", False):  # pragma: no cover - environment error
    raise ImportError(
        f"'datasets' resolves to {getattr(_datasets, '__file__', '?')}, which is not this "
        "project's run-dataset package (Hugging Face's 'datasets' has the same name). Install "
        "chute-segregation in its own virtual environment.")

try:
    __version__ = version("chute-segregation")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"
