"""Parameters of the proposal pipeline: `ProposalConfig`, one sub-config per stage (geomdet/proposals/).

Every tunable of the stages lives here, once, with its unit and the paper's value where it has one. The
defaults follow the paper and its code (geom_rcnn, PCL-based): 1 cm voxel leaf, RANSAC plane at 1-2 cm,
Euclidean clusters at 2 cm tolerance with at least 50 points, crops grown by a 40 % border. The stages beyond
the paper (support rule, fragment filters, crease split, top-of-band drop, occlusion merge, regrown bases, mask
hole filling, recognition-based glue) are on by default;
`ProposalConfig.paper()` turns them all off.

Config files (``geomdet detect --config``) hold the nested form of `ProposalConfig.to_dict`, or the flat keys
of earlier versions (``{"leaf_size": 0.01, "split": false}``), which `ProposalConfig.from_dict` still reads.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np


def _positive(owner: object, *names: str) -> None:
    for name in names:
        if not getattr(owner, name) > 0:
            raise ValueError(f"{type(owner).__name__}.{name} must be positive, got {getattr(owner, name)!r}")


def _at_least_one(owner: object, *names: str) -> None:
    for name in names:
        if int(getattr(owner, name)) < 1:
            raise ValueError(f"{type(owner).__name__}.{name} must be >= 1, got {getattr(owner, name)!r}")


@dataclass(frozen=True)
class VoxelConfig:
    """Depth image -> voxel-hash downsampled cloud (geomdet.proposals.voxels)."""

    leaf_size: float = 0.01
    """voxel grid leaf (metres); the paper's code downsamples at 1 cm."""
    min_depth: float = 0.2
    """nearest valid depth (metres); closer pixels are treated as invalid."""
    max_depth: float = 4.0
    """farthest valid depth (metres)."""
    pixel_stride: int = 2
    """hash every n-th pixel in u and v (the paper's point fraction alpha; 2 keeps a quarter). A 1 cm voxel spans
    two or more Kinect pixels up to ~2.6 m, so voxels stay filled; objects are still measured from all
    their pixels."""

    def __post_init__(self):
        _positive(self, "leaf_size", "max_depth")
        _at_least_one(self, "pixel_stride")
        if self.min_depth >= self.max_depth:
            raise ValueError("VoxelConfig.min_depth must be below max_depth")


@dataclass(frozen=True)
class WorkspaceConfig:
    """Optional pass-through box (geomdet.proposals.workspace)."""

    box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """((x_min, y_min, z_min), (x_max, y_max, z_max)), metres, depth-camera frame; None keeps everything."""

    def __post_init__(self):
        if self.box is not None:
            lo, hi = np.asarray(self.box, dtype=float)
            if lo.shape != (3,) or not np.all(lo < hi):
                raise ValueError("WorkspaceConfig.box (workspace) must be ((x_min, y_min, z_min), "
                                 "(x_max, y_max, z_max)) with min < max")
            object.__setattr__(self, "box", tuple(tuple(float(x) for x in c) for c in self.box))


@dataclass(frozen=True)
class PlaneConfig:
    """RANSAC plane fitting (geomdet.proposals.plane.segment_plane)."""

    distance_threshold: float = 0.015
    """RANSAC inlier distance to the plane (metres; the paper: 1-2 cm)."""
    num_hypotheses: int = 256
    """plane hypotheses per plane, scored in parallel."""
    num_scored: int = 512
    """random voxels each hypothesis is scored on (the winner is then refined on all voxels)."""
    refine_iterations: int = 10
    """least-squares refinements of the winning plane on its inliers, until they stop changing (at most this
    many)."""
    num_refined: int = 1
    """best-scoring distinct hypotheses counted again on all voxels; the most inliers wins. 1: the sample's best,
    refined to convergence, which on real-dev is about as stable over seeds 0-5 (found mean 46.5, min 44 of 64;
    4 or 16: 46.7, 45) at less than half the plane stage's cost (4.3 against 10.4 ms a frame with 4); raise it
    where two large planes of about equal size compete (a 512-voxel sample ranks them by chance)."""
    seed: int = 0
    """RANSAC seed; results are deterministic for a seed."""

    def __post_init__(self):
        _positive(self, "distance_threshold")
        _at_least_one(self, "num_hypotheses", "num_scored", "num_refined")


@dataclass(frozen=True)
class SupportConfig:
    """Which plane is the table (geomdet.proposals.plane.find_support; the rule is in that module's docstring)."""

    rule: bool = True
    """apply the support rule over several planes (beyond the paper); False: the dominant plane is the table."""
    max_planes: int = 4
    """planes extracted as supporting-plane candidates: e.g. floor, wall, table and a big object's face."""
    min_plane_points: int = 300
    """voxels a candidate plane must hold."""
    min_plane_area: float = 0.06
    """a candidate plane's footprint must span this many square metres (a table, not a box face)."""
    min_plane_density: float = 0.15
    """a candidate plane's inliers must fill this fraction of its footprint (leaf-sized cells)."""
    footprint_cell: float = 0.02
    """cell of the grid a plane's footprint is rasterised on (metres)."""
    max_footprint_cells: int = 1 << 22
    """largest grid (cells) a footprint is rasterised on: a plane wider than this many footprint cells gets
    coarser cells, so memory stays bounded whatever the depth image holds (4 Mi cells: 82 m x 82 m at 2 cm)."""
    min_load: int = 50
    """voxels that must stand on a candidate (in its height band, over its footprint) for it to qualify."""
    base_band: float = 0.02
    """metres above the height band's floor where objects standing on a plane have their base."""
    min_bases: int = 10
    """base voxels a candidate needs to qualify ..."""
    min_base_share: float = 0.02
    """... and at least this fraction of its load."""
    dominant_without_bases: bool = True
    """with no candidate qualified by its bases, the dominant free plane qualifies by its load alone unless a
    rival with a load shows bases: hidden bases (steep views, round objects) are no evidence against a plane."""
    parallel_cosine: float = 0.9
    """|cos| between normals above which two planes are parallel."""
    opposed_cosine: float = -0.5
    """cos between the camera-facing normals below which two planes face away from each other (over 120 degrees:
    the underside of an arm over the table, 144; a wall and the table, 90 degrees apart, are not)."""
    face_share_parallel: float = 0.5
    """a plane stands on a parallel one (it is the face of an object on it) when more than this fraction of its
    inliers stands on the other ..."""
    face_share: float = 0.8
    """... and when more than this fraction does, if the two are not parallel."""

    def __post_init__(self):
        _at_least_one(self, "max_planes", "min_plane_points", "min_load", "max_footprint_cells")
        _positive(self, "footprint_cell")


@dataclass(frozen=True)
class HeightBandConfig:
    """What stands on the table: the band of heights above the plane that is clustered
    (geomdet.proposals.height_band)."""

    min_height: float | None = None
    """lowest kept point above the plane (metres); None or anything below the RANSAC inlier distance means that
    distance (the table's inliers are dropped)."""
    max_height: float = 0.5
    """highest kept point above the plane (metres)."""
    drop_cut: bool = True
    """drop the objects whose height reaches within one voxel leaf of max_height: the band cuts them, so they
    are the lower part of something taller (a robot arm reaching in), not an object on the table (beyond the
    paper; geomdet.proposals.height_band.drop_cut_objects)."""

    def __post_init__(self):
        _positive(self, "max_height")


@dataclass(frozen=True)
class ClusterConfig:
    """Euclidean clusters as connected components over the voxels (geomdet.proposals.cluster)."""

    tolerance: float = 0.02
    """Euclidean cluster tolerance between voxel centroids (metres; the paper: 2 cm)."""
    min_voxels: int = 50
    """smallest object, in voxels (downsampled points, as in the paper's code)."""
    max_voxels: int = 25000
    """largest object, in voxels."""
    max_dense_cells: int = 1 << 23
    """largest dense grid (cells) the neighbour lookups use; a larger box falls back to the voxel hash table."""

    def __post_init__(self):
        _positive(self, "tolerance")
        _at_least_one(self, "min_voxels", "max_dense_cells")


@dataclass(frozen=True)
class FilterConfig:
    """Which clusters are objects on the table, not pieces of the table or walls (geomdet.proposals.filters).

    A cluster thinner than min_thickness (+-2 sigma across its flattest axis) and mostly at the table's edge
    (under max_inner_share over the table shrunk by edge_margin) is a piece of the table when it lies parallel
    to it (alignment over fragment_alignment) and lower than fragment_height; it is a wall when it stands
    upright (alignment under wall_alignment) or reaches the top of the height band. A cluster wider than
    max_fragment_width and flat (thickness under wall_flatness of its width) is a wall or a board."""

    enabled: bool = True
    """apply the filters and the table footprint (beyond the paper)."""
    table_margin: float = 0.1
    """margin (metres) around the visible table (the convex hull of the plane's inliers); objects at its edge
    hide the table under and behind them."""
    reach_margins: float = 3
    """voxels more than this many table margins off the visible table are not clustered at all."""
    min_on_table: float = 0.5
    """fraction of a cluster's voxels whose foot must lie on the table grown by table_margin."""
    edge_margin: float = 0.1 / 3
    """the table shrunk by this much (metres) is its inner part; what lies off it is at the edge."""
    max_inner_share: float = 0.5
    """a thin cluster with less than this fraction of its voxels over the inner table is at the edge."""
    min_thickness: float = 0.012
    """clusters thinner than this (metres) may be table pieces or walls."""
    fragment_height: float = 0.03
    """a table piece is lower than this (metres)."""
    fragment_alignment: float = 0.85
    """a table piece's flattest axis has |cos| to the table normal above this (within ~30 degrees)."""
    wall_alignment: float = 0.3
    """a thin cluster at the edge whose flattest axis has |cos| to the normal below this is upright: a wall."""
    max_fragment_width: float = 0.5
    """a cluster wider than this (metres) and flat is a wall or board."""
    wall_flatness: float = 0.05
    """... flat: thickness under this fraction of its width."""
    max_overhang: int = 5
    """an object with at least this many voxels of no object over its footprint, between overhang_gap and
    overhang_reach above its top, is the lower part of something standing right over it (a robot arm over its
    base, a gripper over what it holds), not an object on the table (geomdet.proposals.filters.unclaimed_above);
    0: off."""
    overhang_gap: float = 0.03
    """... higher than the object's top by more than this (metres) ..."""
    overhang_reach: float = 0.1
    """... and by at most this (metres): a gripper hovering higher over an object does not hide it."""


@dataclass(frozen=True)
class SplitConfig:
    """Split clusters of touching or stacked objects at concave creases (beyond the paper, which keeps them
    together; geomdet.proposals.split)."""

    enabled: bool = True
    """split clusters (on mOSD it lifts the overlap F-measure from 0.86 to 0.91)."""
    crease_depth: float = 0.002
    """a voxel whose neighbours sit this far (metres) in front of its tangent plane lies in a crease."""
    crease_range: float = 1.0
    """beyond this depth (metres) crease_depth grows with the squared depth, as the sensor's depth steps and noise
    do (0: the same everywhere)."""
    min_voxels: int = 100
    """clusters of at least this many voxels are split (room for two objects)."""
    min_piece: int = 50
    """pieces under this many voxels (at 1 cm voxels, 50 cm2 of visible surface) are dissolved into their
    neighbours (25 separates more small touching objects: docs/segmentation.md)."""
    piece_with_crease: bool = True
    """measure a piece for min_piece with the crease voxels it regrows into (its visible surface, the crease band
    it lost included), not its crease-free core alone: a small object beside a larger one keeps its piece."""
    max_shared_outline: float = 0.25
    """with piece_with_crease: a piece under min_piece voxels without its crease share stays apart when less than
    this fraction of its outline in the image borders other pieces and it is round (min_roundness): a small object
    beside another, bordered by the table elsewhere; a strip of an object (a bowl's inside) is mostly bordered by
    the rest of it (0: no such test)."""
    min_roundness: float = 0.5
    """the outline test holds only for pieces at least this round: the square root of the ratio of their second to
    first principal variance (a banana's tip, long and thin, is not cut off; 0: any shape)."""
    piece_contrast: float = 25.0
    """with piece_with_crease and a colour image: such a piece also stays apart when its median colour differs by
    more than this (CIE76 delta E) from every piece it touches (0: no colour test). With neither test every such
    piece stays; with tests, one that passes none is dissolved as before."""
    normal_reach: int = 2
    """cells around a voxel its tangent plane is fitted over."""
    min_neighbours: int = 8
    """neighbours a voxel needs for a tangent plane (fewer: not a crease)."""
    crease_dilation: int = 1
    """cells creases are grown by to close gaps."""
    max_crease_width: float = 0.2
    """creases wider than this (metres, +-2 sigma across their length) are concave surfaces (a bowl's inside),
    not junctions: they do not cut."""
    crease_link: float = 1.5
    """crease voxels within this many leaf sizes form one crease."""
    patch_reach: int = 3
    """crease voxels within this many cells of a crease voxel whose kept neighbours within this many cells are
    all creases lie in a concave patch (a bowl's inside, a morphological opening of the crease mask): they do
    not cut, while a junction line running into the patch still does (0: off)."""
    patch_grow: int = 6
    """cells a concave patch grows beyond its opening through its crease (the rim of a bowl's inside, which the
    opening leaves, would cut the bowl in two)."""
    min_patch: int = 20
    """voxels the inside of a concave patch needs (fewer: a pocket where several objects meet, which cuts)."""
    patch_contrast: float = 0.0
    """with a colour image: a concave patch whose neighbouring pieces differ in colour by more than this (CIE76
    delta E of their median colours) is a junction between objects and cuts (`patch_verdicts`; 0: off). 25 gains
    synthetic clutter a little and costs one graspnet object (docs/segmentation.md, session 6): off by default."""
    patch_apart_contrast: float = 0.0
    """with a colour image: a concave patch whose own median colour differs by more than this from every
    neighbouring piece is an object of its own (a small far object all crease band) and is linked on its own
    (`patch_verdicts`; 0: off)."""
    grow_steps: int = 4
    """cells crease and dissolved voxels grow into the nearest piece of their cluster."""
    edge_jump: float = 0.04
    """a voxel whose pixel lies this fraction of its depth behind a neighbouring pixel of another voxel is behind
    a depth edge (an object in front of another) and cuts (0: off)."""

    def __post_init__(self):
        _at_least_one(self, "min_voxels", "min_piece", "min_patch")
        if not 0 <= float(self.min_roundness) <= 1:
            raise ValueError(f"SplitConfig.min_roundness must be in [0, 1], got {self.min_roundness!r}")
        if not 0 <= float(self.max_shared_outline) <= 1:
            raise ValueError(f"SplitConfig.max_shared_outline must be a fraction in [0, 1], got {self.max_shared_outline!r}")
        if float(self.piece_contrast) < 0:
            raise ValueError(f"SplitConfig.piece_contrast must be >= 0 (CIE76 delta E), got {self.piece_contrast!r}")
        if float(self.patch_apart_contrast) < 0:
            raise ValueError(f"SplitConfig.patch_apart_contrast must be >= 0 (CIE76 delta E), got "
                             f"{self.patch_apart_contrast!r}")
        if float(self.patch_contrast) < 0:
            raise ValueError(f"SplitConfig.patch_contrast must be >= 0 (CIE76 delta E), got {self.patch_contrast!r}")
        if float(self.edge_jump) < 0:
            raise ValueError(f"SplitConfig.edge_jump must be >= 0 (a fraction of the depth), got {self.edge_jump!r}")
        for name in ("patch_reach", "patch_grow"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"SplitConfig.{name} must be >= 0 cells, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class MergeConfig:
    """Rejoin the parts of an object the sensor sees as two (beyond the paper; geomdet.proposals.merge)."""

    enabled: bool = True
    """rejoin parts behind an occluder or across a band without depth."""
    max_gap: float = 0.2
    """parts at most this far apart (metres, nearest voxels) are rejoined; nearer than the cluster tolerance
    they are touching objects the split separated."""
    height_tolerance: float = 0.015
    """the parts' tops stand at the same height above the table within this (metres)."""
    see_through_margin: float = 0.01
    """depth farther than the gap by this (metres) sees through it; nearer, a part is in front of it."""
    sample_step: float = 0.005
    """spacing of the samples along the gap (metres)."""


@dataclass(frozen=True)
class BaseConfig:
    """Regrow the base of each object, the band above the table that the plane's inlier distance cut off
    (beyond the paper; geomdet.proposals.bases)."""

    enabled: bool = True
    """regrow bases."""
    min_height: float = 0.006
    """voxels from this height (metres) up to the height band's floor that touch an object join it; at or
    above the floor there is no base."""
    steps: int = 2
    """cells an object grows down into its base."""


@dataclass(frozen=True)
class MaskConfig:
    """Close the pinholes of each object's mask in the label image that are not seen through (beyond the paper;
    geomdet.proposals.masks)."""

    fill_holes: bool = True
    """fill the pinholes."""
    max_hole_fraction: float = 1e-3
    """holes of up to this fraction of the image's pixels are filled."""
    max_behind: float = 0.02
    """hole pixels with depth at most this far (metres) behind the object pixels bordering them join; farther,
    the hole sees through the object (a mug handle's eye)."""

    def __post_init__(self):
        _positive(self, "max_hole_fraction")


@dataclass(frozen=True)
class GlueConfig:
    """With a classifier: rejoin the pieces of one recognised object (beyond the paper;
    geomdet.recognition.glue: the pieces the split cuts from an object with concave parts, like a toy
    airplane). Two proposals within max_gap, one named a class and the other unknown or the same class (or a
    fragment named another class with a doubtful score, or inside its neighbour's box), join when the crop of
    both is named that class and their joint size fits it."""

    enabled: bool = True
    """rejoin recognised pieces (only with a classifier and a colour image)."""
    max_gap: float = 0.02
    """the pieces' 3D boxes lie at most this far apart (metres)."""
    max_fragment: float = 0.25
    """a piece with fewer than this fraction of its neighbour's pixels is a fragment: its own name counts only
    when confident."""
    confident: float = 0.9
    """a fragment named another class than its neighbour with at least this score, and not inside it, is an object
    of its own and is not joined (below it, the name of a small crop is doubtful and the joint crop's name
    decides; above 1 every fragment's name is doubtful, the rule before issue 15's session 3)."""
    inside: float = 0.5
    """a fragment with more than this share of its 3D box within its neighbour's is a part of it (a wing in front
    of the airplane's body) whatever its name."""

    def __post_init__(self):
        _positive(self, "max_fragment")
        if float(self.confident) < 0.0:
            raise ValueError(f"GlueConfig.confident must be a score >= 0, got {self.confident!r}")
        if not 0.0 <= float(self.inside) <= 1.0:
            raise ValueError(f"GlueConfig.inside must be a share in [0, 1], got {self.inside!r}")


@dataclass(frozen=True)
class CropConfig:
    """Image boxes and crops (geomdet.proposals.objects)."""

    border: float = 0.4
    """crop border: the image box grows by this fraction of its size (paper: 40 %)."""

    def __post_init__(self):
        if self.border < 0:
            raise ValueError(f"CropConfig.border must be >= 0, got {self.border}")


# flat key of earlier config files -> (sub-config, field)
FLAT_KEYS = {
    "leaf_size": ("voxels", "leaf_size"), "min_depth": ("voxels", "min_depth"), "max_depth": ("voxels", "max_depth"),
    "pixel_stride": ("voxels", "pixel_stride"), "workspace": ("workspace", "box"),
    "distance_threshold": ("plane", "distance_threshold"), "num_hypotheses": ("plane", "num_hypotheses"),
    "num_scored": ("plane", "num_scored"), "seed": ("plane", "seed"), "max_planes": ("support", "max_planes"),
    "min_plane_points": ("support", "min_plane_points"), "min_plane_area": ("support", "min_plane_area"),
    "min_plane_density": ("support", "min_plane_density"), "min_height": ("band", "min_height"),
    "max_height": ("band", "max_height"), "base_height": ("bases", "min_height"),
    "cluster_tolerance": ("cluster", "tolerance"), "max_cluster_size": ("cluster", "max_voxels"),
    "min_thickness": ("filters", "min_thickness"), "fragment_height": ("filters", "fragment_height"),
    "max_fragment_width": ("filters", "max_fragment_width"), "min_on_table": ("filters", "min_on_table"),
    "table_margin": ("filters", "table_margin"), "split": ("split", "enabled"),
    "crease_depth": ("split", "crease_depth"), "merge_occluded": ("merge", "enabled"), "border": ("crops", "border"),
    "max_crease_width": ("split", "max_crease_width"), "glue_recognised": ("glue", "enabled"),
    "fill_holes": ("masks", "fill_holes"),
}


@dataclass(frozen=True)
class ProposalConfig:
    """Parameters of the geometric proposals, one sub-config per stage (see this module's docstring)."""

    voxels: VoxelConfig = field(default_factory=VoxelConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    plane: PlaneConfig = field(default_factory=PlaneConfig)
    support: SupportConfig = field(default_factory=SupportConfig)
    band: HeightBandConfig = field(default_factory=HeightBandConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    bases: BaseConfig = field(default_factory=BaseConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    crops: CropConfig = field(default_factory=CropConfig)
    glue: GlueConfig = field(default_factory=GlueConfig)

    @classmethod
    def paper(cls) -> "ProposalConfig":
        """Exactly the paper's pipeline: the dominant plane is the table, every cluster of min..max voxels in the
        height band is an object; no support rule, filters, split, top-of-band drop, merge, regrown bases, hole
        filling or glue."""
        return cls(band=HeightBandConfig(drop_cut=False), support=SupportConfig(rule=False),
                   filters=FilterConfig(enabled=False), split=SplitConfig(enabled=False),
                   merge=MergeConfig(enabled=False), bases=BaseConfig(enabled=False),
                   masks=MaskConfig(fill_holes=False), glue=GlueConfig(enabled=False))

    @property
    def cut_height(self) -> float:
        """Floor of the height band (metres): voxels up to it are dropped with the table. The band's min_height,
        but never below the RANSAC inlier distance."""
        return max(self.band.min_height or 0.0, self.plane.distance_threshold)

    def to_dict(self) -> dict:
        """The nested form: {stage: {field: value}}."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ProposalConfig":
        """From the nested form (`to_dict`), the flat keys of earlier versions (FLAT_KEYS; ``min_cluster_size``
        sets the cluster minimum, the support load, the split's piece minimum and candidate size, and the bases a
        candidate plane needs, and ``table_margin`` the edge margin, as they did), or both (flat keys win)."""
        stages = {f.name: f.type for f in fields(cls)}
        unknown = set(d) - set(stages) - set(FLAT_KEYS) - {"min_cluster_size"}
        if unknown:
            raise ValueError(f"unknown proposal parameter(s): {', '.join(sorted(unknown))}")
        defaults = cls()
        parts = {}
        for name in stages:
            sub = d.get(name)
            if isinstance(sub, dict):
                own = {f.name for f in fields(getattr(defaults, name))}
                bad = set(sub) - own
                if bad:
                    raise ValueError(f"unknown {name} parameter(s): {', '.join(sorted(bad))}")
                parts[name] = sub
            elif sub is not None and name not in FLAT_KEYS:
                raise ValueError(f"proposal parameter {name!r} must be an object of {name} parameters")
        flat: dict[str, dict] = {}
        if "min_cluster_size" in d:
            n = int(d["min_cluster_size"])
            flat.setdefault("cluster", {})["min_voxels"] = n
            flat.setdefault("support", {}).update(min_load=n, min_bases=n // 5)
            flat.setdefault("split", {}).update(min_piece=n, min_voxels=2 * n)
        if "table_margin" in d:  # the inner table followed the margin
            flat.setdefault("filters", {})["edge_margin"] = float(d["table_margin"]) / 3
        for key, (stage, name) in FLAT_KEYS.items():
            if key in d and not (key in stages and isinstance(d[key], dict)):
                flat.setdefault(stage, {})[name] = d[key]
        out = {}
        for name in stages:
            values = {**parts.get(name, {}), **flat.get(name, {})}
            if name == "workspace" and values.get("box") is not None:
                values["box"] = tuple(tuple(float(x) for x in c) for c in values["box"])
            out[name] = replace(getattr(defaults, name), **values)
        return cls(**out)
