"""Torch modules -> ONNX graphs whose large constants live in the bundle's ``.npy`` files.

:func:`export_module` traces a module with the dynamo exporter (``optimize=False``: see
docs/design.md §4) and then :func:`link_arrays` turns every initializer that is one of the bundle's
arrays into an ONNX external-data reference into that array's ``.npy`` file (offset = the
``.npy`` header length). Several graphs can so share one copy of each basis, and the arrays
stay readable with ``numpy.load``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

import fv_runtime
from fv_runtime.bundle import read_npy_header
from fv_runtime.contract import CONTRACT_VERSION, META_CONTRACT_VERSION, META_GRAPH_NAME, GraphSpec, Manifest

log = logging.getLogger(__name__)

OPSET = 20


class ExportError(RuntimeError):
    """The exporter produced a graph that does not do what it must."""


def export_versions() -> dict[str, str]:
    """The versions that wrote a bundle's graphs (its manifest's provenance records them)."""
    return {"fv": fv_runtime.__version__, "torch": torch.__version__, "onnx": onnx.__version__, "numpy": np.__version__}


def amend_manifest(m: Manifest, graphs: dict[str, GraphSpec], digests: dict[str, str], provenance: dict) -> Manifest:
    """``m`` with ``graphs`` (name -> spec) added or replaced, the sha256 of their files
    (``digests``: file -> hex) and ``provenance`` entries merged in: for graphs put into an
    existing bundle in place."""
    return Manifest(m.contract_version, m.model, m.dims, m.arrays, {**m.graphs, **graphs}, {**m.files, **digests},
                    m.licences, {**m.provenance, **provenance})


# torch's exporter logs a warning per torchvision operator it cannot register (we use none)
_TORCH_CHATTER_LOGGERS = ("torch.onnx._internal.exporter._registration",)


@contextlib.contextmanager
def quiet_tracing():
    """Trace and export without torch's progress prints, warnings and registration logs (kept
    in a debug log record when the block ends)."""
    chatter = io.StringIO()
    loggers = [logging.getLogger(n) for n in _TORCH_CHATTER_LOGGERS]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings(), contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
        if chatter.getvalue().strip():
            log.debug("torch.onnx.export: %s", chatter.getvalue().strip())


def export_module(module: torch.nn.Module, args: tuple, input_names: list[str], output_names: list[str]) -> onnx.ModelProto:
    """Trace ``module(*args)`` to an ONNX model with the given input and output names."""
    module.eval()
    with quiet_tracing():
        program = torch.onnx.export(
            module, args, dynamo=True, optimize=False, opset_version=OPSET,
            input_names=input_names, output_names=output_names, verbose=False,
        )
    return program.model_proto


def npy_data_offset(path: Path) -> int:
    """Byte offset of the data in a ``.npy`` file (the header length)."""
    return read_npy_header(path)[3]


def link_arrays(model: onnx.ModelProto, arrays: dict[str, tuple[str, Path]]) -> list[str]:
    """Point initializers at bundle arrays instead of embedding them.

    Args:
        model: modified in place.
        arrays: initializer name -> (location relative to the graph file, path of the ``.npy``).

    Returns the names linked. Raises :class:`ExportError` when an initializer's bytes differ
    from the array it is to be linked to.
    """
    linked = []
    for init in model.graph.initializer:
        if init.name not in arrays:
            continue
        location, path = arrays[init.name]
        stored = np.load(path, allow_pickle=False)
        traced = onnx.numpy_helper.to_array(init)
        if traced.shape != stored.shape or traced.dtype != stored.dtype or traced.tobytes() != stored.tobytes():
            raise ExportError(f"initializer {init.name} differs from the bundle array {location}")
        offset = npy_data_offset(path)
        init.ClearField("raw_data")
        del init.external_data[:]
        init.data_location = onnx.TensorProto.EXTERNAL
        for key, value in (("location", location), ("offset", str(offset)), ("length", str(stored.nbytes))):
            entry = init.external_data.add()
            entry.key, entry.value = key, value
        linked.append(init.name)
    missing = sorted(set(arrays) - set(linked))
    if missing:
        raise ExportError(f"the traced graph has no initializer for {', '.join(missing)}")
    return linked


def finish_graph(model: onnx.ModelProto, graph_name: str, path: Path) -> None:
    """Name the graph, stamp the contract metadata, check the model and save it to ``path``."""
    model.graph.name = graph_name
    model.producer_name = "fv_export"
    del model.metadata_props[:]
    for key, value in ((META_GRAPH_NAME, graph_name), (META_CONTRACT_VERSION, CONTRACT_VERSION)):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    path.write_bytes(model.SerializeToString(deterministic=True))
    try:
        onnx.checker.check_model(str(path))
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"graph {graph_name} is not a valid ONNX model: {exc}") from None
    log.debug("wrote graph %s (%d bytes)", path, path.stat().st_size)
