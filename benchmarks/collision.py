"""Self-collision benchmark: BVH detection + conical penalty against the all-pairs baseline.

Mesh: the procedural ellipsoid body of ``jsmplx.collision._demo_body`` trimmed to the official
SMPL-X face count (20,908), in a pose with real self-contact (left forearm through the torso,
right hand on the thigh and pelvis, thighs and knees pressed together), parts labelled by SMPL-X
joint and filtered as SMPLify-X does. float32, one CPU device. Timed: detection alone
(build + traverse + exact test), the penalty with its gradient on the detected pairs, and both
in one ``jit``, at B = 1 and (``vmap``) B = 16; the baseline is the all-pairs detection
(``find_collisions_brute_force``, box prefilter then the same exact test) in the same run.

    python -m benchmarks.collision [--reps 20] [--no-write]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jsmplx import collision as C
from jsmplx.collision import demo_body, level_capacities
from jsmplx.collision import find_collisions_with_level_counts as _detect

from ._common import append_results, command_line, env_line

N_FACES = 20_908
MAX_COLLISIONS = 1024
# Capacities sized from the level counts of this mesh (printed below) with head-room: part
# filtering keeps at most ~12k node pairs on any level, so levels stop growing at max_pairs.
TUNED = dict(node_capacity=12, max_pairs=16_384, max_candidates=4096)
UNFILTERED = dict(node_capacity=8, max_pairs=None, max_candidates=16_384)


def _times(fn, reps):
    jax.block_until_ready(fn())
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return 1e3 * float(np.min(out)), 1e3 * float(np.median(out))


def _temp_mib(jitted, *args):
    mem = jitted.lower(*args).compile().memory_analysis()
    if mem is None:
        return float("nan")
    total = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
    return total / 2**20


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--no-write", action="store_true", help="print only, leave RESULTS.md")
    ap.add_argument("--quick", action="store_true", help="5 repetitions, B = 4, one baseline call")
    args = ap.parse_args(argv)
    if args.quick:
        args.reps, args.batch = 5, 4

    v, f, parts = demo_body(
        arm_flex=np.deg2rad(90),
        contact=True,
        torso_subdiv=4,
        head_subdiv=4,
        limb_subdiv=3,
        hand_subdiv=2,
        n_faces=N_FACES,
    )
    tri = jnp.asarray(v[f], jnp.float32)
    faces, fparts = jnp.asarray(f), jnp.asarray(parts)
    parents = jnp.asarray(C.SMPLX_PARENTS, jnp.int32)
    # the part masks packed on the host, as jsmplx.self_collision does for the fit
    kw_base = dict(faces=faces, face_parts=fparts, part_parents=parents)
    kw = dict(kw_base, part_bits=jnp.asarray(C.part_pair_bits(np.asarray(parents))))

    def detect(t):
        return C.find_collisions(t, MAX_COLLISIONS, **kw, **TUNED)

    def detect_in_program(t):  # baseline: the masks built from part_parents in the program
        return C.find_collisions(t, MAX_COLLISIONS, **kw_base, **TUNED)

    # the fixed leaf order of the fit (jsmplx.self_collision): built once from the rest pose
    v_rest, f_rest, p_rest = demo_body(arm_flex=0.0, contact=False, torso_subdiv=4,
                                       head_subdiv=4, limb_subdiv=3, hand_subdiv=2,
                                       n_faces=N_FACES)  # fmt: skip
    assert np.array_equal(f_rest, f) and np.array_equal(p_rest, parts)
    tree = C.leaf_tree(f, v_rest, parts, np.asarray(parents))

    def detect_refit(t):
        return C.find_collisions(t, MAX_COLLISIONS, tree=tree, **TUNED)

    def penalty(t, pairs):
        return jax.value_and_grad(C.penetration_penalty)(t, pairs)

    def both(t):
        pairs, count, overflow = detect(t)
        e, g = penalty(t, pairs)
        return e, g, count, overflow

    det_j, pen_j, both_j = jax.jit(detect), jax.jit(penalty), jax.jit(both)
    pairs, count, overflow = det_j(tri)
    assert not bool(overflow), "tuned capacities overflowed"
    counts = None if args.quick else np.asarray(
        jax.jit(lambda t: _detect(t, MAX_COLLISIONS, faces, fparts, parents,
                                  C.SMPLX_IGNORED_PART_PAIRS, 0.0, 32, 1 << 17, 1 << 16)[3])(tri)
    )  # fmt: skip
    caps = level_capacities(N_FACES, TUNED["node_capacity"], TUNED["max_pairs"], 0)[:-1]

    rows = []
    t_det = _times(lambda: det_j(tri), args.reps)
    t_pen = _times(lambda: pen_j(tri, pairs), args.reps)
    t_both = _times(lambda: both_j(tri), args.reps)
    mem_both = _temp_mib(both_j, tri)
    rows.append(("1", "detection", *t_det, 1))
    det_p = jax.jit(detect_in_program)
    assert np.array_equal(np.asarray(det_p(tri)[0]), np.asarray(pairs))
    rows.append(("1", "detection, part masks built in the program (baseline)",
                 *_times(lambda: det_p(tri), args.reps), 1))  # fmt: skip
    det_r = jax.jit(detect_refit)
    rpairs, rcount, _ = det_r(tri)
    assert {tuple(p) for p in np.asarray(rpairs)[: int(rcount)]} == {
        tuple(p) for p in np.asarray(pairs)[: int(count)]}, "the refitted tree found other pairs"
    rows.append(("1", "detection, fixed leaf order (`leaf_tree` of the rest pose)",
                 *_times(lambda: det_r(tri), args.reps), 1))  # fmt: skip
    rows.append(("1", "penalty + gradient (pairs given)", *t_pen, 1))
    rows.append(("1", "detection + penalty + gradient", *t_both, 1))

    # B = 16: the same body under small random rigid jitters, vmapped.
    rng = np.random.default_rng(0)
    shifts = jnp.asarray(1e-3 * rng.standard_normal((args.batch, 1, 1, 3)), jnp.float32)
    batch = tri[None] + shifts
    mem_vboth = float("nan")
    if not args.quick:  # --quick: only the lax.map form, the one the fit uses
        vboth = jax.jit(jax.vmap(both))
        _, _, bcount, boverflow = vboth(batch)
        assert not bool(jnp.any(boverflow))
        t_vboth = _times(lambda: vboth(batch), max(3, args.reps // 4))
        mem_vboth = _temp_mib(vboth, batch)
        rows.append((str(args.batch), "detection + penalty + gradient, vmap", *t_vboth, args.batch))
    mboth = jax.jit(lambda b: jax.lax.map(both, b))
    t_mboth = _times(lambda: mboth(batch), max(3, args.reps // 4))
    rows.append((str(args.batch), "detection + penalty + gradient, lax.map", *t_mboth, args.batch))
    if args.quick:
        mem_vboth = _temp_mib(mboth, batch)  # the lax.map form's buffers instead

    # Unfiltered detection (no body parts: every non-adjacent pair counts), for reference.
    ucount = None
    if not args.quick:
        unf = jax.jit(lambda t: C.find_collisions(t, 4096, faces=faces, **UNFILTERED))
        _, ucount, uover = unf(tri)
        t_unf = _times(lambda: unf(tri), args.reps)
        rows.append(("1", "detection, no part filter", *t_unf, 1))

    # Baseline: all pairs, same exact test, in the same run.
    brute = jax.jit(lambda t: C.find_collisions_brute_force(t, MAX_COLLISIONS, **kw_base))
    bpairs, bcount1, bover = brute(tri)
    same = {tuple(p) for p in np.asarray(pairs)[: int(count)]} == {
        tuple(p) for p in np.asarray(bpairs)[: int(bcount1)]
    }
    t_brute = _times(lambda: brute(tri), 1 if args.quick else 2)
    ratio = t_brute[0] / t_det[0]

    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load = os.getloadavg()
    lines = [
        f"Mesh: procedural ellipsoid body, {N_FACES:,} faces (official SMPL-X count), pose with "
        f"self-contact; float32; SMPL-X part filter. Pairs found: {int(count)} "
        + (
            f"({int(ucount)} without the part filter)"
            if ucount is not None
            else "(--quick: the unfiltered run and the per-level counts are left out)"
        )
        + f"; all-pairs baseline finds the same set: {same}. "
        f"Load average during the run: {load[0]:.1f} / {load[1]:.1f} on "
        f"{os.cpu_count()} cores (the machine is shared; min is the cleaner figure).",
        "",
        "| B | step | min ms | median ms | ms per mesh (min) |",
        "|---:|---|---:|---:|---:|",
    ]
    for b, name, tmin, tmed, nb in rows:
        lines.append(f"| {b} | {name} | {tmin:.1f} | {tmed:.1f} | {tmin / nb:.2f} |")
    lines.append(f"| 1 | all-pairs baseline detection | {t_brute[0]:.0f} | {t_brute[1]:.0f} | "
                 f"{t_brute[0]:.0f} |")  # fmt: skip
    lines += [
        "",
        f"BVH detection vs all-pairs baseline (B = 1, min): **{ratio:.0f}x** faster.  ",
        f"Cadence: the penalty with its gradient on reused pairs costs {t_pen[0]:.1f} ms against "
        f"{t_det[0]:.1f} ms for a detection, so evaluations that reuse pairs (e.g. inside the line "
        f"search, with detection once per iteration) cost ~{100 * t_pen[0] / t_both[0]:.0f}% of "
        f"one that detects.  ",
        f"Capacities: max_collisions {MAX_COLLISIONS}, {TUNED}; level buffers {list(caps)}.  ",
        f"Node pairs kept per level (ample capacities): "
        f"{counts.tolist() if counts is not None else 'not counted'}.  ",
        f"XLA buffers (arguments + outputs + temporaries): {mem_both:.1f} MiB at B = 1, "
        f"{mem_vboth:.1f} MiB at B = {args.batch}; process peak RSS {peak_rss:.0f} MiB.",
    ]
    if not args.quick:
        lines += ["", _refit_table(args.reps)]
    body = "\n".join(lines)
    print(env_line())
    print(body)
    if not args.no_write:
        cmd = command_line("collision", argv)
        append_results("Collision", body, cmd)
    return 0


def _refit_table(reps: int, n_poses: int = 32) -> str:
    """The fit's detections with the fixed leaf order (``jsmplx.self_collision``'s default)
    against a Morton tree rebuilt per pose (``tree=None``), on the embedded procedural body of
    official size in ``n_poses`` random poses (``jsmplx.sample_body_poses``, seed 11): pairs,
    node pairs kept per level, and time per detection of 2 meshes inside one compiled loop
    (the fit's form: under ``lax.map``, buffers kept across iterations), alternated."""
    import dataclasses

    import jsmplx
    from jsmplx import synthetic

    model = jsmplx.load_model(synthetic.model_path(layout="smplx"))
    refit = jsmplx.self_collision(model)
    rebuilt = dataclasses.replace(refit, tree=None)
    poses = jnp.asarray(jsmplx.sample_body_poses(n_poses, 11), jnp.float32)
    verts = jax.jit(jax.vmap(lambda q: jsmplx.forward(
        model, jsmplx.SMPLXParams(body_pose=q)).vertices))(poses)  # fmt: skip

    def levels(sc: jsmplx.SelfCollision):
        # the detection of sc with its per-level counts: the tree, or the faces and parts
        kw = dict(ignored_part_pairs=C.SMPLX_IGNORED_PART_PAIRS, margin=sc.margin,
                  node_capacity=sc.node_capacity, max_pairs=sc.max_pairs,
                  max_candidates=sc.max_candidates, faces=None, face_parts=None,
                  part_parents=None)  # fmt: skip
        if sc.tree is not None:
            kw["tree"] = sc.tree
        else:
            kw.update(faces=sc.faces, face_parts=sc.face_parts, part_parents=sc.part_parents,
                      part_bits=sc.part_bits)  # fmt: skip
        return jax.jit(jax.vmap(lambda v: _detect(v[sc.faces], sc.max_collisions, **kw)))(verts)

    a, b = levels(rebuilt), levels(refit)
    ok = ~np.asarray(a[2]) & ~np.asarray(b[2])
    sets = lambda r, i: {tuple(p) for p in np.asarray(r[0][i])[: int(r[1][i])]}  # noqa: E731
    same = all(sets(a, i) == sets(b, i) for i in range(n_poses) if ok[i])
    n_loop = 20

    def looped(sc: jsmplx.SelfCollision):
        def run(v):
            def step(i, acc):  # a new input each iteration: nothing is hoisted out of the loop
                return acc + jnp.sum(jax.vmap(sc.detect)(v + i * 1e-9)[1])
            return jax.lax.fori_loop(0, n_loop, step, jnp.int32(0))
        return jax.jit(run)

    fa, fb = looped(rebuilt), looped(refit)
    two = verts[:2]
    jax.block_until_ready((fa(two), fb(two)))
    ta, tb = [], []
    for _ in range(max(6, reps // 2)):
        for fn, acc in ((fa, ta), (fb, tb)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(two))
            acc.append(1e3 * (time.perf_counter() - t0) / n_loop)
    la, lb = np.asarray(a[3]), np.asarray(b[3])
    caps = level_capacities(refit.faces.shape[0], refit.node_capacity,
                            refit.max_pairs, refit.max_candidates)  # fmt: skip
    return "\n".join([
        f"The fit's detections (`jsmplx.self_collision` of the embedded procedural body, "
        f"{refit.faces.shape[0]:,} faces, capacities {refit.node_capacity} / {refit.max_pairs}"
        f" / {refit.max_candidates}) in {n_poses} random poses (`sample_body_poses`, seed 11): "
        f"the fixed leaf order of `leaf_tree` (default) against a Morton tree rebuilt for each "
        f"pose (`tree=None`). Same pairs in every pose where neither overflowed: {same}; "
        f"poses with an overflow: {int(np.asarray(a[2]).sum())} rebuilt, "
        f"{int(np.asarray(b[2]).sum())} fixed; poses with a level over its buffer: "
        f"{int((la > np.asarray(caps)).any(1).sum())} rebuilt, "
        f"{int((lb > np.asarray(caps)).any(1).sum())} fixed.",
        "",
        "| tree | node pairs per level, mean over the poses (levels 8–15) | max (levels 8–15) | "
        "ms per detection of 2 meshes in a compiled loop, min / median |",
        "|---|---|---|---:|",
        f"| rebuilt per pose (Morton) | {la.mean(0)[8:].astype(int).tolist()} | "
        f"{la.max(0)[8:].tolist()} | {min(ta):.2f} / {np.median(ta):.2f} |",
        f"| fixed leaf order (default) | {lb.mean(0)[8:].astype(int).tolist()} | "
        f"{lb.max(0)[8:].tolist()} | {min(tb):.2f} / {np.median(tb):.2f} |",
        "",
        f"Refitted against rebuilt (min): **{min(ta) / min(tb):.2f}x** faster.",
    ])


if __name__ == "__main__":
    sys.exit(main())
