"""The built-in Buchaillard 2009 tongue model, loaded into immutable values.

Data: ``sim/data/buchaillard2009`` (BSD-style licence in ``LICENSE`` there; cite the papers in
``CITATION.md`` there). Frame: +x posterior (the tip has the smallest x), +z up, y lateral;
``_L`` bundles lie at y < 0, ``_R`` at y > 0. Units: metres and newtons.

Hex node order (ANSYS/VTK), the same order the voxel mesh uses::

        7-------6
       /|      /|
      4-------5 |        nodes 0-3: one face, counter-clockwise seen from outside-opposite,
      | 3-----|-2        nodes 4-7: the opposite face in the same order
      |/      |/
      0-------1
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

GROUPS = ("GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL")
"""The 11 muscle groups; all but SL are split into _L and _R bundles."""


class ReferenceModelError(ValueError):
    """The reference model data is inconsistent (index out of range, inverted hex, ...)."""


@dataclass(frozen=True)
class MuscleBundle:
    """One muscle bundle of the reference model.

    ``elements``: (k,) int, hexes the bundle occupies. ``fibres``: chains of node indices;
    consecutive pairs are the fibre segments. ``max_force``: this bundle's maximum force in N
    (paired groups split the group force equally between _L and _R).
    """

    name: str
    group: str
    side: str  # "left", "right" or "both"
    elements: np.ndarray
    fibres: tuple[np.ndarray, ...]
    max_force: float

    @property
    def segments(self) -> np.ndarray:
        """(s, 2) int: every fibre segment as a node-index pair."""
        return np.concatenate([np.stack([f[:-1], f[1:]], axis=1) for f in self.fibres])


@dataclass(frozen=True)
class ReferenceModel:
    """The Buchaillard hex tongue. Arrays are read-only.

    ``nodes``: (948, 3) float, m; the first ``tissue_node_count`` are tissue nodes, the last two
    the styloid points. ``hexes``: (740, 8) int in the order drawn in the module docstring.
    """

    nodes: np.ndarray
    tissue_node_count: int
    hexes: np.ndarray
    styloid_nodes: dict[str, int]
    jaw_nodes: np.ndarray
    hyoid_nodes: np.ndarray
    named_nodes: dict[str, int]
    muscles: tuple[MuscleBundle, ...]

    @property
    def fixed_nodes(self) -> np.ndarray:
        """(k,) int: jaw and hyoid attachment nodes (the styloid points are fixed too but belong
        to no element)."""
        return np.union1d(self.jaw_nodes, self.hyoid_nodes)

    @property
    def tip(self) -> np.ndarray:
        """(3,) float: rest position of the tongue tip node, m."""
        return self.nodes[self.named_nodes["tip"]]

    def muscle(self, name: str) -> MuscleBundle:
        for m in self.muscles:
            if m.name == name:
                return m
        raise KeyError(f"no muscle bundle named {name!r}; known: {[m.name for m in self.muscles]}")

    def bundles_of(self, name: str) -> tuple[MuscleBundle, ...]:
        """Bundles for a group name (``GGP`` -> both sides) or a bundle name (``GGP_L``)."""
        hits = tuple(m for m in self.muscles if m.name == name or m.group == name)
        if not hits:
            raise KeyError(
                f"unknown muscle {name!r}: use a group ({', '.join(GROUPS)}) or a bundle "
                f"({', '.join(m.name for m in self.muscles)})"
            )
        return hits


def hex_volumes(nodes: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """(E,) float: volume of each trilinear hex (exact, by 2x2x2 Gauss quadrature of det J)."""
    from sim.hexmesh import hex_gauss_jacobians

    dets, weights = hex_gauss_jacobians(nodes, hexes)
    return dets @ weights


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def parse_reference(data: dict) -> ReferenceModel:
    """Build and validate a :class:`ReferenceModel` from the JSON structure of tongue.json."""
    try:
        nodes = np.asarray(data["nodes"], dtype=float)
        hexes = np.asarray(data["hexes"], dtype=np.int64)
        n_tissue = int(data["tissue_node_count"])
        sty = {k: int(data["styloid_nodes"][k]) for k in ("left", "right")}
        jaw = np.asarray(data["jaw_attachment_nodes"], dtype=np.int64)
        hyoid = np.asarray(data["hyoid_attachment_nodes"], dtype=np.int64)
        named = {k: int(v) for k, v in data["named_nodes"].items()}
        raw_muscles = data["muscles"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ReferenceModelError(f"reference model data is malformed: {exc!r}") from exc

    if nodes.ndim != 2 or nodes.shape[1] != 3 or not np.all(np.isfinite(nodes)):
        raise ReferenceModelError("nodes must be a finite (N, 3) array")
    if hexes.ndim != 2 or hexes.shape[1] != 8:
        raise ReferenceModelError("hexes must be an (E, 8) array")

    def check_index(name: str, idx: np.ndarray, limit: int) -> None:
        if idx.size and (idx.min() < 0 or idx.max() >= limit):
            raise ReferenceModelError(
                f"{name}: index out of range [0, {limit}) (min {idx.min()}, max {idx.max()})"
            )

    check_index("hexes", hexes, n_tissue)
    check_index("jaw_attachment_nodes", jaw, n_tissue)
    check_index("hyoid_attachment_nodes", hyoid, n_tissue)
    check_index("styloid_nodes", np.array(list(sty.values())), len(nodes))
    check_index("named_nodes", np.array(list(named.values())), n_tissue)

    vol = hex_volumes(nodes, hexes)
    bad = np.flatnonzero(vol <= 0)
    if bad.size:
        raise ReferenceModelError(f"hexes {bad[:10].tolist()} have non-positive volume")

    muscles = []
    for m in raw_muscles:
        name = str(m["name"])
        elements = np.asarray(m["elements"], dtype=np.int64)
        check_index(f"muscle {name} elements", elements, len(hexes))
        fibres = []
        for f in m["fibres"]:
            chain = np.asarray(f, dtype=np.int64)
            if chain.size < 2:
                raise ReferenceModelError(f"muscle {name}: a fibre needs at least 2 nodes")
            check_index(f"muscle {name} fibres", chain, len(nodes))
            fibres.append(_readonly(chain))
        side = str(m["side"])
        force = float(m["group_max_force_N"]) / (2.0 if side in ("left", "right") else 1.0)
        muscles.append(
            MuscleBundle(
                name=name,
                group=str(m["group"]),
                side=side,
                elements=_readonly(elements),
                fibres=tuple(fibres),
                max_force=force,
            )
        )

    return ReferenceModel(
        nodes=_readonly(nodes),
        tissue_node_count=n_tissue,
        hexes=_readonly(hexes),
        styloid_nodes=sty,
        jaw_nodes=_readonly(jaw),
        hyoid_nodes=_readonly(hyoid),
        named_nodes=named,
        muscles=tuple(muscles),
    )


def data_path(name: str):
    """Path (a Traversable) of a file shipped in ``sim/data/buchaillard2009``."""
    return resources.files("sim") / "data" / "buchaillard2009" / name


@lru_cache(maxsize=1)
def load_reference() -> ReferenceModel:
    """The built-in Buchaillard 2009 tongue (cached; the value is immutable)."""
    with data_path("tongue.json").open("r", encoding="utf-8") as fh:
        return parse_reference(json.load(fh))


@lru_cache(maxsize=1)
def load_palate():
    """The hard palate surface (trimesh.Trimesh, metres), for display."""
    import trimesh

    with data_path("palate.obj").open("rb") as fh:
        return trimesh.load(fh, file_type="obj", force="mesh", process=True)
