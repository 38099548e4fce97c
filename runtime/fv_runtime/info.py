"""``fv-runtime info``: what a bundle holds, as text or as a JSON object."""

from __future__ import annotations

from typing import Any

from .bundle import Bundle


def bundle_info(bundle: Bundle) -> dict[str, Any]:
    """Dimensions, graphs, sizes and provenance of ``bundle`` as a JSON-ready dict."""
    m = bundle.manifest
    sizes = {name: (bundle.root / name).stat().st_size for name in m.files}
    return {
        "bundle": str(bundle.root),
        "sha256": bundle.sha256,
        "contract_version": m.contract_version,
        "model": m.model,
        "dims": m.dims,
        "graphs": {k: {"role": g.role, "file": g.file, "bytes": sizes[g.file]} for k, g in m.graphs.items()},
        "arrays": {k: {"dtype": a.dtype, "shape": list(m.resolve_shape(a.shape, k)), "bytes": sizes[a.file]}
                   for k, a in m.arrays.items()},
        "total_bytes": sum(sizes.values()) + (bundle.root / "manifest.json").stat().st_size,
        "licences": list(m.licences),
        "provenance": m.provenance,
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def format_info(info: dict[str, Any]) -> str:
    """Human-readable text of :func:`bundle_info`."""
    lines = [
        f"bundle      {info['bundle']}",
        f"sha256      {info['sha256']}",
        f"contract    {info['contract_version']}",
        f"model       {info['model'].get('name', '?')} ({info['model'].get('units', '?')})",
        "dims        " + ", ".join(f"{k} {v}" for k, v in info["dims"].items()),
        f"size        {_mb(info['total_bytes'])} in {len(info['graphs']) + len(info['arrays'])} graphs and arrays",
        "graphs",
    ]
    lines += [f"  {k:<22} {g['role']:<8} {_mb(g['bytes'])}" for k, g in info["graphs"].items()]
    lines.append("arrays")
    lines += [f"  {k:<22} {a['dtype']:<8} {str(a['shape']):<14} {_mb(a['bytes'])}" for k, a in info["arrays"].items()]
    prov = info["provenance"]
    if prov:
        lines.append("provenance")
        for k in sorted(prov):
            v = prov[k]
            if k == "explained_variance" and isinstance(v, dict):
                for basis, rows in v.items():
                    cells = ", ".join(f"{n}: {100 * r:.2f}%" for n, r in rows)
                    lines.append(f"  explained variance {basis:<5} {cells}")
            else:
                lines.append(f"  {k:<22} {v}")
    if info["licences"]:
        lines.append("licences    " + ", ".join(info["licences"]))
    return "\n".join(lines)
