"""The objects to recognise: object sets of 2D polygons, extruded, loaded by their spec.

An object set is either ``reference`` (the paper's 10 polygons, recovered from the authors'
meshes) or ``generated:SEED:N`` (N polygons from the paper's procedure, seeded). Both become an
`ObjectSet`: polygons as (V, 2) float64 arrays, counter-clockwise, in metres, in the object frame
(the frame whose origin is where the object's base sits; the world places that frame).

The polygons' geometry is `common.sim.polygons`'; the two kinds of set come from
`common.sim.reference_objects` and `common.sim.generated_objects`, and the files PyBullet loads
from `common.sim.object_files`.
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config.schema import default_reference_dir
from common.sim.generated_objects import generate_polygons
from common.sim.object_files import BUILD_VERSION, build_atomically, checked_cache_dir, write_object_files
from common.sim.polygons import ObjectSetError, as_polygon_array, symmetry_centre, symmetry_order
from common.sim.reference_objects import reference_polygons

DEFAULT_HEIGHT = 0.05

_GENERATED_SPEC = re.compile(r"^generated:(?P<seed>[^:]*):(?P<count>[^:]*)$")


@dataclass(frozen=True)
class ObjectSet:
    """The polygons of one object set; the class index of an object is its index here."""

    spec: str
    polygons: tuple[np.ndarray, ...]
    height: float = DEFAULT_HEIGHT

    def __post_init__(self) -> None:
        if not isinstance(self.spec, str) or not self.spec:
            raise ObjectSetError(f"spec must be a non-empty string, got {self.spec!r}")
        if not (isinstance(self.height, (int, float)) and math.isfinite(self.height) and self.height > 0):
            raise ObjectSetError(f"height must be a positive number of metres, got {self.height!r}")
        polygons = tuple(as_polygon_array(p, f"{self.spec} polygon {i}") for i, p in enumerate(self.polygons))
        if len(polygons) < 2:
            raise ObjectSetError(f"{self.spec}: an object set needs at least 2 polygons, got {len(polygons)}")
        object.__setattr__(self, "polygons", polygons)
        object.__setattr__(self, "height", float(self.height))

    # Arrays have no single truth value, so equality and hashing go through the geometry.
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObjectSet):
            return NotImplemented
        return (
            self.spec == other.spec
            and self.height == other.height
            and len(self.polygons) == len(other.polygons)
            and all(np.array_equal(a, b) for a, b in zip(self.polygons, other.polygons))
        )

    def __hash__(self) -> int:
        return hash((self.spec, self.height, self.fingerprint()))

    @property
    def num_classes(self) -> int:
        return len(self.polygons)

    def fingerprint(self) -> str:
        """16 hex digits of sha256 over the height and coordinates rounded to a micrometre.

        Rounding makes the fingerprint survive a round trip through text files; adding 0.0 turns
        -0.0 into 0.0 so that both print alike.
        """
        digest = hashlib.sha256(f"h={self.height:.6f}".encode())
        for polygon in self.polygons:
            rounded = np.round(polygon, 6) + 0.0
            digest.update(b"|" + ";".join(f"{x:.6f},{y:.6f}" for x, y in rounded).encode())
        return digest.hexdigest()[:16]

    @functools.cached_property
    def symmetry_orders(self) -> tuple[int, ...]:
        """Each polygon's rotational symmetry order (`symmetry_order`), computed once per set."""
        return tuple(symmetry_order(p) for p in self.polygons)

    @functools.cached_property
    def symmetry_centres(self) -> tuple[np.ndarray, ...]:
        """Each polygon's centroid in its object frame, about which its symmetry turns it."""
        return tuple(symmetry_centre(p) for p in self.polygons)

    def cache_dir_name(self) -> str:
        """The set's directory under ``<cache_dir>/objects/``: readable key plus content hash."""
        key = re.sub(r"[^A-Za-z0-9._-]+", "_", self.spec).strip("_") or "set"
        digest = hashlib.sha256(f"{BUILD_VERSION}|{self.fingerprint()}".encode()).hexdigest()[:16]
        return f"{key}-{digest}"

    def urdf_paths(self, cache_dir: Path | None = None) -> list[Path]:
        """One URDF per object, in class order; builds the set's files if they are missing."""
        root = checked_cache_dir(cache_dir) / "objects" / self.cache_dir_name()
        build_atomically(root, lambda directory: write_object_files(directory, self.spec, self.fingerprint(),
                                                                    self.height, self.polygons))
        paths = [root / f"{i}.urdf" for i in range(self.num_classes)]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise ObjectSetError(f"cache directory {root} is incomplete ({missing[0].name} missing); delete it to rebuild")
        return paths


def load_object_set(spec: str, reference_dir: Path | None = None) -> ObjectSet:
    """``reference`` (the paper's 10 polygons) or ``generated:SEED:N`` (N >= 2, SEED >= 0)."""
    if not isinstance(spec, str):
        raise ObjectSetError(f"object set spec must be a string, got {spec!r}")
    text = spec.strip()
    if text == "reference":
        root = Path(reference_dir) if reference_dir is not None else default_reference_dir()
        polygons = reference_polygons(root, DEFAULT_HEIGHT)
        return ObjectSet("reference", tuple(polygons), DEFAULT_HEIGHT)
    match = _GENERATED_SPEC.match(text)
    if match is None:
        raise ObjectSetError(f"unknown object set {spec!r}; expected 'reference' or 'generated:SEED:N'")
    seed_text, count_text = match["seed"].strip(), match["count"].strip()
    if not seed_text.isdigit():
        raise ObjectSetError(f"object set {spec!r}: SEED must be a non-negative integer, got {seed_text!r}")
    if not count_text.isdigit():
        raise ObjectSetError(f"object set {spec!r}: N must be an integer, got {count_text!r}")
    seed, count = int(seed_text), int(count_text)
    if count < 2:
        raise ObjectSetError(f"object set {spec!r}: N must be at least 2 (recognition needs two classes), got {count}")
    # The canonical spec ("generated:7:3" for "generated:007:3") keys caches and checkpoints.
    return ObjectSet(f"generated:{seed}:{count}", tuple(generate_polygons(seed, count)), DEFAULT_HEIGHT)


# --------------------------------------------------------------------------------------------
# Pictures


def render_object_set(object_set: ObjectSet, path: Path) -> Path:
    """Draw every polygon of the set in a grid of subplots, titled by class index, to a PNG."""
    # The Agg canvas directly, not pyplot: no global backend switch, safe in worker processes.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon as PolygonPatch

    if not isinstance(object_set, ObjectSet):
        raise ObjectSetError(f"render_object_set needs an ObjectSet, got {type(object_set).__name__}")
    path = Path(path)
    count = object_set.num_classes
    columns = math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    figure = Figure(figsize=(2.2 * columns, 2.2 * rows + 0.5))
    FigureCanvasAgg(figure)
    # One scale for every panel so that sizes compare at a glance.
    reach = max(float(np.abs(p).max()) for p in object_set.polygons) * 1.1
    for index, coords in enumerate(object_set.polygons):
        axes = figure.add_subplot(rows, columns, index + 1)
        axes.add_patch(PolygonPatch(coords, closed=True, facecolor="0.6", edgecolor="black"))
        axes.plot([0], [0], "r+")  # the object frame's origin, where the world places the object
        axes.set_xlim(-reach, reach)
        axes.set_ylim(-reach, reach)
        axes.set_aspect("equal")
        axes.set_xticks([])
        axes.set_yticks([])
        axes.set_title(str(index))
    figure.suptitle(f"{object_set.spec}  ({object_set.fingerprint()})")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=100)
    return path
