"""Self-collision penalizer of SMPLify-X (REFERENCE §7, supplementary §2).

Detection (no gradient): :func:`find_collisions` builds a linear BVH over the posed triangles
inside ``jit`` and returns the intersecting face pairs, filtered by body part; with a
:class:`LeafTree` (:func:`leaf_tree`, built once from the rest pose) it keeps one leaf order and
refits the boxes of each pose.
Penalty (differentiable): :func:`penetration_penalty` evaluates the conical distance field of
eq. (1)–(4) on those pairs.
"""

from ._brute import find_collisions_brute_force as find_collisions_brute_force
from ._bvh import LeafTree as LeafTree
from ._bvh import _detect as find_collisions_with_level_counts
from ._bvh import find_collisions as find_collisions
from ._bvh import leaf_tree as leaf_tree
from ._bvh import level_capacities as level_capacities
from ._bvh import morton_codes as morton_codes
from ._bvh import morton_order as morton_order
from ._parts import SMPLX_IGNORED_PART_PAIRS as SMPLX_IGNORED_PART_PAIRS
from ._parts import SMPLX_PARENTS as SMPLX_PARENTS
from ._parts import face_parts_from_weights as face_parts_from_weights
from ._parts import filter_pairs as filter_pairs
from ._parts import load_part_segmentation as load_part_segmentation
from ._parts import part_pair_bits as part_pair_bits
from ._parts import part_pair_mask as part_pair_mask
from ._penalty import cone_field as cone_field
from ._penalty import penetration_penalty as penetration_penalty
from ._tritri import triangles_intersect as triangles_intersect


def demo_body(**kwargs: object) -> tuple:
    """A standing ellipsoid test body: vertices, faces and face parts
    (:func:`jsmplx.collision._demo_body.demo_body`; imported on first use, it needs trimesh)."""
    from ._demo_body import demo_body as build

    return build(**kwargs)  # type: ignore[arg-type]


__all__ = [
    "find_collisions",
    "find_collisions_brute_force",
    "find_collisions_with_level_counts",
    "demo_body",
    "penetration_penalty",
    "cone_field",
    "triangles_intersect",
    "morton_codes",
    "morton_order",
    "level_capacities",
    "LeafTree",
    "leaf_tree",
    "filter_pairs",
    "part_pair_mask",
    "part_pair_bits",
    "face_parts_from_weights",
    "load_part_segmentation",
    "SMPLX_PARENTS",
    "SMPLX_IGNORED_PART_PAIRS",
]
