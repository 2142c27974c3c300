"""Render labelled sweeps from a world: points, classes, instances, boxes, exact flow."""
from __future__ import annotations

import numpy as np

from flowkit.data.frame import Frame
from flowkit.runtime.geometry import invert_rigid
from flowkit.sim.raycast import GROUND, MISS, cast, rotate
from flowkit.sim.sensor import SENSOR_OPTIONS, SensorConfig, make_sensor
from flowkit.sim.street import STREET_OPTIONS, StreetConfig, StreetWorld

WORLD_SECONDS = 5.0
RETRO_REFLECT = 0.8  # reflectivity from which a surface returns like a retro-reflector


def _split_options(options: dict, scene_options: set):
    sensor_opts = {k: v for k, v in options.items() if k in SENSOR_OPTIONS and k != "kind"}
    world_opts = {k: v for k, v in options.items() if k in scene_options}
    unknown = set(options) - set(sensor_opts) - set(world_opts) - {"noise"}
    if unknown:
        raise TypeError(f"unknown world option(s) {sorted(unknown)}; sensor options: {sorted(SENSOR_OPTIONS - {'kind'})}, "
                        f"scene options: {sorted(scene_options)}, noise")
    if options.get("noise") is False:  # shorthand for an ideal sensor
        sensor_opts.update(range_noise=0.0, dropout=0.0)
    return sensor_opts, world_opts


def make_sequence(seed: int, frames: int = 10, sensor=None, scene: str = "street", **options) -> list[Frame]:
    """A labelled synthetic sequence, deterministic from ``seed``.

    ``sensor`` is a preset name ("vlp16", "vlp32", "hdl64", "vls128",
    "depth_camera") or a :class:`SensorConfig`; the default is "vlp32" for the
    street and "depth_camera" for the tabletop. Sensor fields (beams, fov,
    azimuth_step, rate_hz, range_noise, dropout, max_range, ...) and scene
    density fields (street: moving_cars, trucks, pedestrians, cyclists,
    parked_cars, trees, ego_speed, ...; tabletop: objects, moving_share, ...)
    can be overridden as keywords. ``noise=False`` turns off range noise and
    dropouts. ``scene="tabletop"`` renders small objects moving on a table.

    Every returned frame has flow: the world is simulated one step past the
    last frame.
    """
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    world, cfg = build_world(seed, int(frames), sensor, scene, **options)
    return render(world, cfg, int(frames), seed)


def build_world(seed: int, frames: int, sensor=None, scene: str = "street", **options):
    """The world and sensor that :func:`make_sequence` renders (tests query the world's true surfaces)."""
    if scene == "tabletop":
        from flowkit.sim.tabletop import TABLETOP_OPTIONS, TabletopWorld, make_tabletop_config
        sensor_opts, world_opts = _split_options(options, TABLETOP_OPTIONS)
        cfg = make_sensor(sensor or "depth_camera", **sensor_opts)
        rng = np.random.default_rng([int(seed), 1])
        world = TabletopWorld(rng, (frames + 1) / cfg.rate_hz, make_tabletop_config(world_opts))
    elif scene == "street":
        sensor_opts, world_opts = _split_options(options, STREET_OPTIONS)
        if world_opts.get("style") == "mesh" and options.get("noise") is not False:
            # Domain randomization: each sequence gets its own sensor effects; options given win.
            from flowkit.sim.sensor import realistic_effects
            sensor_opts = {**realistic_effects(np.random.default_rng([int(seed), 3])), **sensor_opts}
        cfg = make_sensor(sensor or "vlp32", **sensor_opts)
        rng = np.random.default_rng([int(seed), 0])
        # The world is laid out for at least 5 s, so shorter sequences of one seed are prefixes of
        # each other (frame k is the same whatever the length asked for).
        duration = max(WORLD_SECONDS, (frames + 1) / cfg.rate_hz)
        world = StreetWorld(rng, duration, StreetConfig(**world_opts), horizon=cfg.max_range)
    else:
        raise ValueError(f"scene must be 'street' or 'tabletop', got {scene!r}")
    return world, cfg


def render(world, cfg: SensorConfig, frames: int, seed: int) -> list[Frame]:
    dirs_sensor = cfg.directions()
    dt = 1.0 / cfg.rate_hz
    ego = [world.ego_pose(k * dt) for k in range(frames + 1)]
    actor = [world.actor_poses(k * dt) for k in range(frames + 1)]
    bias = None
    if (cfg.beam_bias > 0 or cfg.beam_tilt > 0) and cfg.kind == "lidar":
        # Fixed for the sequence: a beam's calibration error is the same in every sweep. Rays are
        # stored beam by beam (see SensorConfig.directions).
        calib = np.random.default_rng([int(seed), 4])
        per_ray = len(dirs_sensor) // int(cfg.beams)
        bias = np.repeat(calib.normal(0.0, cfg.beam_bias, int(cfg.beams)), per_ray)
        tilt = np.deg2rad(np.repeat(calib.normal(0.0, cfg.beam_tilt, int(cfg.beams)), per_ray))
        el = np.arcsin(np.clip(dirs_sensor[:, 2], -1, 1)) + tilt
        az = np.arctan2(dirs_sensor[:, 1], dirs_sensor[:, 0])
        dirs_sensor = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    out = []
    for k in range(frames):
        rng = np.random.default_rng([int(seed), 2, k])
        out.append(_render_frame(world, cfg, dirs_sensor, ego[k], ego[k + 1], actor[k], actor[k + 1], k * dt, rng,
                                 bias=bias))
    return out


MIXED = -4  # index of a mixed-pixel return in the air between two surfaces (background)


def _reflectivity(world, prims, meshes, prim, face, xyz):
    refl = prims.reflect[np.maximum(prim, 0)] if len(prims) else np.zeros(len(prim))
    refl = np.where(prim == MIXED, 0.2, refl)
    g = prim == GROUND
    if g.any():
        refl = np.where(g, 0.0, refl)
        refl[g] = world.ground_reflectance(xyz[g, 0], xyz[g, 1])
    if face is not None:
        on_mesh = face >= 0
        refl = np.where(on_mesh, 0.0, refl)
        refl[on_mesh] = meshes.reflect[face[on_mesh]]
    return refl


def _mixed_pixels(cfg, rng_t, index, normal, face, rng, edge_m: float = 0.3):
    """A spinning lidar's beam has a footprint: where it straddles a depth edge, the return can
    lie anywhere between the two surfaces. With probability ``cfg.mixed_pixels`` the nearer ray
    of each edge (azimuth neighbours on one beam, ``edge_m`` or more apart) returns such a blend;
    it takes the labels of a surface it ends within ``edge_m`` of, else it is background."""
    n_az = int(round(360.0 / cfg.azimuth_step))
    r = np.where(index == MISS, np.inf, rng_t).reshape(-1, n_az)
    nxt = np.roll(r, -1, axis=1)
    near_is_here = r < nxt
    with np.errstate(invalid="ignore"):
        gap = np.abs(nxt - r)
    edge = np.isfinite(r) & np.isfinite(nxt) & (gap >= edge_m)
    edge &= rng.random(edge.shape) < cfg.mixed_pixels
    rows, cols = np.nonzero(edge)
    here = rows * n_az + cols
    there = rows * n_az + (cols + 1) % n_az
    near = np.where(near_is_here[rows, cols], here, there)
    far = np.where(near_is_here[rows, cols], there, here)
    w = rng.random(len(near))
    span = rng_t[far] - rng_t[near]
    rng_t = rng_t.copy()
    rng_t[near] = rng_t[near] + w * span
    # Labels as a box-based labeller would give them: a blend close to one surface belongs to
    # it; one in the air between them is background (its motion is nobody's).
    take = (1.0 - w) * span <= edge_m
    between = (w * span > edge_m) & ~take
    index = index.copy()
    index[near[take]] = index[far[take]]
    index[near[between]] = MIXED
    normal = normal.copy()
    normal[near[take]] = normal[far[take]]
    if face is not None:
        face = face.copy()
        face[near[take]] = face[far[take]]
        face[near[between]] = -1
    return rng_t, index, normal, face


def _render_frame(world, cfg, dirs_sensor, E0, E1, A0, A1, t, rng, cull: bool = True, bias=None) -> Frame:
    R = E0[:3, :3]
    origin = E0[:3, 3] + R[:, 2] * cfg.mount_height
    dirs = rotate(dirs_sensor, R)
    prims = world.scene(A0, E0[:2, 3], cfg.max_range)
    rng_t, index, normal = cast(origin, dirs, prims, cfg.max_range, rng, world.terrain, cull=cull)
    meshes, face = None, None
    if any(a.mesh is not None for a in world.actors):
        from flowkit.sim import mesh_cast
        meshes = mesh_cast.pose_meshes(world.actors, A0, t, E0[:2, 3], cfg.max_range)
        t_mesh, face, n_mesh = mesh_cast.cast(meshes, origin, dirs, rng)
        nearer = t_mesh < np.where(index == MISS, np.inf, rng_t)
        rng_t = np.where(nearer, t_mesh, rng_t)
        index = np.where(nearer, mesh_cast.MESH, index)
        normal[nearer] = n_mesh[nearer]
        face = np.where(nearer, face, -1)
    if cfg.mixed_pixels > 0 and cfg.kind == "lidar":
        rng_t, index, normal, face = _mixed_pixels(cfg, rng_t, index, normal, face, rng)
    if bias is not None:
        rng_t = rng_t + bias
    keep = np.isfinite(rng_t) & (rng_t >= cfg.min_range) & (rng_t <= cfg.max_range) & (index != MISS)
    if cfg.dropout > 0:
        keep &= rng.random(len(keep)) >= cfg.dropout
    idx = np.flatnonzero(keep)
    prim = index[idx]
    hit_face = face[idx] if face is not None else None
    r = rng_t[idx]
    if cfg.range_noise > 0 or cfg.range_noise_per_m > 0:
        # Depth cameras: error grows with depth squared; lidar: constant sigma (plus a share of range).
        sigma = cfg.range_noise * (r * r if cfg.kind == "depth_camera" else 1.0) + cfg.range_noise_per_m * r
        r = r + rng.normal(0.0, 1.0, len(r)) * sigma
    pw = origin + r[:, None] * dirs[idx]
    refl = _reflectivity(world, prims, meshes, prim, hit_face, pw)
    cosi = np.abs(np.einsum("ij,ij->i", normal[idx], dirs[idx]))
    if cfg.grazing_dropout > 0 or cfg.dark_dropout > 0:
        # Real returns fade at grazing incidence and from dark surfaces far away (tyres, black paint).
        lost = cfg.grazing_dropout * (1.0 - cosi) ** 2
        lost = lost + cfg.dark_dropout * np.clip(1.0 - refl / 0.3, 0.0, 1.0) * np.clip(r / 50.0, 0.0, 1.0)
        ok = rng.random(len(idx)) >= lost
        idx, prim, r, pw, refl, cosi = idx[ok], prim[ok], r[ok], pw[ok], refl[ok], cosi[ok]
        hit_face = hit_face[ok] if hit_face is not None else None
    owner = np.where(prim >= 0, prims.owner[np.maximum(prim, 0)], -1)
    if hit_face is not None:
        on_mesh = hit_face >= 0
        owner[on_mesh] = meshes.owner[hit_face[on_mesh]]

    # Ground truth: move each actor point with its actor's rigid motion t -> t+1 (each limb's own
    # motion on an articulated mesh).
    qw = pw.copy()
    t1 = t + 1.0 / cfg.rate_hz
    for a in np.unique(owner[owner >= 0]):
        actor = world.actors[a]
        sel = owner == a
        if actor.mesh is not None:
            M = mesh_cast.part_motion(actor, A0[a], A1[a], t, t1)
            part = meshes.part[hit_face[sel]] if hit_face is not None else np.zeros(sel.sum(), int)
            for p in np.unique(part):
                rows = np.flatnonzero(sel)[part == p]
                if not np.array_equal(M[p], np.eye(4)):
                    qw[rows] = rotate(pw[rows], M[p][:3, :3]) + M[p][:3, 3]
            continue
        if np.array_equal(A0[a], A1[a]):
            continue  # parked or standing: exactly zero object motion
        M = A1[a] @ invert_rigid(A0[a])
        qw[sel] = rotate(pw[sel], M[:3, :3]) + M[:3, 3]
    inv0, inv1 = invert_rigid(E0), invert_rigid(E1)
    p_ego = rotate(pw, inv0[:3, :3]) + inv0[:3, 3]
    flow = (rotate(qw, inv1[:3, :3]) + inv1[:3, 3]) - p_ego
    flow_comp = rotate(qw - pw, inv0[:3, :3])

    n_cls = len(world.class_names)
    classes = np.full(len(idx), -1, np.int16)
    instance = np.zeros(len(idx), np.int32)
    labelled = owner >= 0
    actors = world.actors
    cls_of = np.array([a.class_index for a in actors], np.int16)
    tid_of = np.array([a.track_id for a in actors], np.int32)
    if labelled.any():
        classes[labelled] = cls_of[owner[labelled]]
        instance[labelled] = tid_of[owner[labelled]]
    assert n_cls == 0 or classes.max(initial=-1) < n_cls

    # Intensity on the VLP-32C scale AV2 stores: 0-100 for diffuse surfaces (reflectivity times
    # incidence, with speckle), 101-255 for retro-reflectors (lane paint, sign plates).
    speckle = rng.uniform(0.8, 1.2, len(idx))
    retro = refl >= RETRO_REFLECT
    intensity = np.where(retro, 101 + 154 * (0.3 + 0.7 * cosi) * speckle,
                         100 * refl * (0.2 + 0.8 * cosi) * speckle)
    intensity = np.clip(intensity, 0, 255)

    boxes = []
    for a in np.unique(owner[labelled]):
        P = inv0 @ A0[a]
        l, w, h = actors[a].size
        c = P[:3, :3] @ np.array([0.0, 0.0, h / 2]) + P[:3, 3]
        yaw = np.arctan2(P[1, 0], P[0, 0])
        boxes.append([c[0], c[1], c[2], l, w, h, yaw, actors[a].class_index, actors[a].track_id])
    points = np.column_stack([p_ego, intensity]).astype(np.float32)
    return Frame(points=points, pose=E0, timestamp=t, classes=classes, class_names=world.class_names,
                 instance=instance, boxes=np.array(boxes, float).reshape(-1, 9), is_ground=prim == GROUND,
                 flow=flow.astype(np.float32), flow_compensated=flow_comp.astype(np.float32))
