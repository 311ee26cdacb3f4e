"""Turn a user's mesh (OBJ, STL, PLY, GLB/GLTF, OFF) into a cordex object asset.

Region specs select faces of the input mesh, in the file's own coordinates and units::

    [NAME=]box:xmin,ymin,zmin,xmax,ymax,zmax   faces whose centroid lies in the box
    [NAME=]sphere:x,y,z,r                      faces whose centroid lies in the ball
    [NAME=]plane:nx,ny,nz,d                    faces whose centroid c has n.c > d
    [NAME=]faces:0,5,7-12  or  faces:FILE      explicit face indices (FILE: .npy or text)
    [NAME=]group:NAME                          a named sub-mesh of a GLB/OBJ scene

Functional regions are named ``functional_<NAME>`` and avoidance regions ``avoid_<NAME>``.
Region specs are applied before any unit conversion or scaling. The file's coordinates are then
converted to metres (``units``: m, cm, mm, in, or auto) and *after that* multiplied by ``scale``:
size in metres = size in the file x metres per unit x scale.

The mesh is repaired where that is safe (duplicate vertices, degenerate and duplicate faces,
inconsistent winding, small holes) and rejected with the reason otherwise (non-manifold edges,
holes that cannot be filled, NaN coordinates, a size implausible for the category). A mesh of
several closed pieces is checked for overlaps: overlapping or touching pieces (a V-HACD collision
file, a scan exported part by part) are replaced by their watertight boolean union, so that
volume, mass and inertia count every point once; pieces that do not touch are kept and reported
in the asset's ``metadata["warnings"]``.

Size check: every category declares ``size_range``, the plausible largest extent of its objects
(the generated objects of the category lie inside it). An imported object must lie within
0.5x-2x of that range after units and scale: lenient, since real objects vary more than the
generators, but a wrong unit (10x, 25.4x, 1000x) is caught. ``size_check=False`` accepts any
size (with a warning).
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..errors import CordexError
from .asset import ObjectAsset, check_object_name, file_object_name, resolve_category
from .categories import CATEGORIES

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres", "in": "inches"}
SIZE_SLACK = (0.5, 2.0)  # an imported object may be this much smaller / larger than its category's size_range
BODY_COLOR, FUNCTIONAL_COLOR, AVOID_COLOR = (0.62, 0.62, 0.64), (0.2, 0.7, 0.3), (0.85, 0.2, 0.2)


def _load(path: str):
    import trimesh

    if not os.path.isfile(path):
        raise CordexError(path, "no such file")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:
        raise CordexError(path, f"cannot read mesh: {e}") from None
    groups = {}
    if isinstance(loaded, trimesh.Scene):
        meshes, start = [], 0
        for name, geom in loaded.geometry.items():
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                continue
            groups[name] = np.arange(start, start + len(geom.faces))
            start += len(geom.faces)
            meshes.append(geom)
        if not meshes:
            raise CordexError(path, "file contains no triangle mesh")
        mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise CordexError(path, f"file contains no triangle mesh ({type(loaded).__name__})")
    if len(mesh.faces) == 0:
        raise CordexError(path, "mesh has no faces")
    return mesh, groups


def _parse_floats(s: str, n: int, spec: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in s.split(",")])
    except ValueError:
        raise CordexError(f"region '{spec}'", "expected comma-separated numbers") from None
    if v.shape != (n,):
        raise CordexError(f"region '{spec}'", f"expected {n} numbers, got {v.size}")
    return v


def select_faces(spec: str, centroids: np.ndarray, groups: dict) -> tuple[str | None, np.ndarray]:
    """Face indices selected by a region spec; returns (name or None, indices)."""
    name, body = (spec.split("=", 1) if "=" in spec.split(":", 1)[0] else (None, spec))
    if ":" not in body:
        raise CordexError(f"region '{spec}'", "expected KIND:ARGS (box, sphere, plane, faces, group)")
    kind, args = body.split(":", 1)
    nf = len(centroids)
    if kind == "box":
        b = _parse_floats(args, 6, spec)
        sel = np.all((centroids >= b[:3]) & (centroids <= b[3:]), axis=1)
    elif kind == "sphere":
        b = _parse_floats(args, 4, spec)
        sel = np.linalg.norm(centroids - b[:3], axis=1) <= b[3]
    elif kind == "plane":
        b = _parse_floats(args, 4, spec)
        sel = centroids @ b[:3] > b[3]
    elif kind == "faces":
        if os.path.isfile(args):
            idx = _face_file(args, spec)
        else:
            idx = []
            for tok in args.split(","):
                try:
                    if "-" in tok:
                        a, b_ = tok.split("-")
                        idx.extend(range(int(a), int(b_) + 1))
                    else:
                        idx.append(int(tok))
                except ValueError:
                    raise CordexError(f"region '{spec}'", f"bad face index '{tok}' (or no such file)") from None
        idx = np.asarray(idx, np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= nf):
            raise CordexError(f"region '{spec}'", f"face indices must be in [0, {nf - 1}]")
        sel = np.zeros(nf, bool)
        sel[idx] = True
    elif kind == "group":
        if args not in groups:
            raise CordexError(f"region '{spec}'", f"no sub-mesh named '{args}' (have: {', '.join(groups) or 'none'})")
        sel = np.zeros(nf, bool)
        sel[groups[args]] = True
    else:
        raise CordexError(f"region '{spec}'", f"unknown kind '{kind}' (box, sphere, plane, faces, group)")
    return name, np.nonzero(sel)[0]


def _repair(mesh, path: str) -> list[str]:
    """Safe repairs in place; returns what was done. Face order may change: track via face_group."""
    import trimesh

    done = []
    n_v = len(mesh.vertices)
    mesh.merge_vertices()
    if len(mesh.vertices) < n_v:
        done.append(f"merged {n_v - len(mesh.vertices)} duplicate vertices")
    keep = mesh.nondegenerate_faces()
    if (~keep).any():
        mesh.update_faces(keep)
        done.append(f"removed {int((~keep).sum())} degenerate faces")
    uniq = mesh.unique_faces()
    if (~uniq).any():
        mesh.update_faces(uniq)
        done.append(f"removed {int((~uniq).sum())} duplicate faces")
    mesh.remove_unreferenced_vertices()
    edges = mesh.edges_sorted
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if (counts > 2).any():
        raise CordexError(path, f"non-manifold mesh: {int((counts > 2).sum())} edges are shared by more than two faces")
    if not mesh.is_watertight:
        before = int((counts == 1).sum())
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            _fill_loops(mesh)
        if not mesh.is_watertight:
            raise CordexError(path, f"mesh is not watertight: {before} open edges, and its holes could not be filled")
        done.append(f"filled holes ({before} open edges)")
    if not mesh.is_winding_consistent or mesh.volume < 0:
        trimesh.repair.fix_normals(mesh)
        done.append("fixed face winding / orientation")
    if not mesh.is_winding_consistent or mesh.volume <= 0:
        raise CordexError(path, "cannot orient the faces consistently")
    return done


def _fill_loops(mesh, max_loop: int = 256):
    """Close each boundary loop with a fan around its centroid (consistent winding)."""
    f = np.asarray(mesh.faces)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inv.reshape(-1)] == 1]
    nxt = {int(a): int(b) for a, b in boundary}
    if len(nxt) != len(boundary):
        return  # a vertex on two holes: leave it to the caller to reject
    verts, faces = list(np.asarray(mesh.vertices)), list(f)
    seen = set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, cur = [], start
        while cur not in seen:
            seen.add(cur)
            loop.append(cur)
            cur = nxt.get(cur)
            if cur is None or len(loop) > max_loop:
                return
        if cur != start or len(loop) < 3:
            return
        c = len(verts)
        verts.append(np.mean([verts[i] for i in loop], axis=0))
        for a, b in zip(loop, loop[1:] + loop[:1]):
            faces.append(np.array([b, a, c]))
    mesh.vertices, mesh.faces = np.array(verts), np.array(faces)


def _decompose(vertices, faces, method: str, threshold: float) -> list[np.ndarray]:
    if method == "hull":
        return [np.asarray(vertices)]
    try:
        import coacd
    except ImportError:
        raise CordexError("--collision coacd", "coacd is not installed (pip install coacd), or use --collision hull") from None
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)), threshold=threshold, max_convex_hull=32)
    return [np.asarray(p[0], np.float64) for p in parts]


def import_mesh(path: str, category: str, functional: list[str], avoid: list[str] = (), units: str = "m",
                name: str | None = None, fingers: list[str] | None = None, density: float | None = None,
                collision: str = "coacd", threshold: float = 0.05, center: bool = True, scale: float = 1.0,
                size_check: bool = True) -> ObjectAsset:
    """A user's mesh as an :class:`ObjectAsset`.

    Region specs are in the file's coordinates; ``units`` converts the file to metres (``auto``:
    the unit under which the object, after ``scale``, has a plausible size for the category), then
    ``scale`` multiplies the result. ``size_check`` refuses a final size outside 0.5x-2x of the
    category's ``size_range``. The asset's metadata records ``units`` (the unit used),
    ``units_reason``, ``user_scale`` (``scale``), ``scale`` (metres per file unit, both together),
    ``size_check``, ``components`` (pieces, bodies, union), ``repairs`` and ``warnings``.
    """
    category = resolve_category(category)
    cat = CATEGORIES[category]
    scale = _check_scale(scale)
    if units != "auto" and units not in UNITS:
        raise CordexError(f"--units {units}", f"choose one of {', '.join(UNITS)} or auto")
    if not functional:
        raise CordexError(path, "need at least one --functional region")
    name = file_object_name(path) if name is None else check_object_name(name, f"--name {name}")
    designated = _fingers(fingers) if fingers else cat.designated_fingers
    mesh, groups = _load(path)
    v = np.asarray(mesh.vertices, np.float64)
    if not np.all(np.isfinite(v)):
        raise CordexError(path, f"{int((~np.isfinite(v)).any(1).sum())} vertices are NaN or infinite")
    # label faces of the input mesh, then carry the labels through the repairs
    centroids = v[np.asarray(mesh.faces)].mean(axis=1)
    label = np.zeros(len(mesh.faces), np.int64)  # 0 body, k>0 region k-1
    region_names = []
    for kind, specs in (("functional", functional), ("avoid", avoid)):
        for i, spec in enumerate(specs):
            nm, idx = select_faces(spec, centroids, groups)
            full = f"{kind}_{nm}" if nm else (kind if len(specs) == 1 else f"{kind}_{i}")
            if full in region_names:
                raise CordexError(f"region '{spec}'", f"duplicate region name '{full}'")
            if len(idx) == 0:
                lo, hi = v.min(0), v.max(0)
                raise CordexError(f"region '{spec}'", f"selects no faces (mesh bounds {lo.round(4).tolist()} .. {hi.round(4).tolist()})")
            clash = label[idx] > 0
            if clash.any():
                raise CordexError(f"region '{spec}'", f"overlaps region '{region_names[label[idx][clash][0] - 1]}'")
            region_names.append(full)
            label[idx] = len(region_names)
    import trimesh

    colors = None
    if isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind == "face":
        colors = np.asarray(mesh.visual.face_colors[:, :3], np.float64) / 255.0
    work = trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)
    work.face_attributes["label"] = label
    if colors is not None:
        work.face_attributes["color"] = colors
    repairs = _repair(work, path)
    # trimesh keeps face_attributes in step with update_faces; filled holes get the body label
    lab = np.asarray(work.face_attributes.get("label", np.zeros(0)), np.int64)
    if len(lab) < len(work.faces):
        lab = np.concatenate([lab, np.zeros(len(work.faces) - len(lab), np.int64)])
    faces = np.asarray(work.faces, np.int64)
    face_colors = np.tile(BODY_COLOR, (len(faces), 1))
    if colors is not None and "color" in work.face_attributes and len(work.face_attributes["color"]) == len(faces):
        face_colors = np.asarray(work.face_attributes["color"], np.float64)
    else:
        colors = None
    unit, reason, size_info, warnings = _choose_units(float(work.extents.max()), units, scale, cat, path, size_check)
    factor = UNITS[unit] * scale
    verts = np.asarray(work.vertices, np.float64) * factor
    verts, faces, lab, face_colors, components, more_repairs, more_warnings = _merge_pieces(verts, faces, lab, face_colors)
    repairs += more_repairs
    warnings += more_warnings
    offset = -0.5 * (verts.min(0) + verts.max(0)) if center else np.zeros(3)
    verts = verts + offset
    regions = {}
    for k, rn in enumerate(region_names, start=1):
        idx = np.nonzero(lab == k)[0]
        if len(idx) == 0:
            if components["union"]:
                raise CordexError(f"region '{rn}'", "lies inside another piece of the mesh: the union of the overlapping "
                                                   "pieces has none of its faces")
            raise CordexError(f"region '{rn}'", "lost all its faces during mesh repair")
        regions[rn] = idx
        if colors is None:
            face_colors[idx] = FUNCTIONAL_COLOR if rn.startswith("functional") else AVOID_COLOR
    pieces = _decompose(verts, faces, collision, threshold)
    asset = ObjectAsset(
        name=name, category=category, vertices=verts, faces=faces,
        face_colors=face_colors, regions=regions, collision=pieces, designated_fingers=designated,
        metadata={"generator": "import", "source": os.path.basename(path), "units": unit, "units_reason": reason,
                  "user_scale": scale, "scale": factor, "size_check": size_info, "components": components,
                  "origin_offset": offset.tolist(), "repairs": repairs, "warnings": warnings, "collision": collision,
                  "region_specs": {"functional": list(functional), "avoid": list(avoid)},
                  "density": density or cat.density},
    )
    asset.compute_mass_properties(density or cat.density)
    return asset.validate(path)


def _check_scale(scale) -> float:
    """The ``--scale`` factor as a float: a finite number > 0."""
    if isinstance(scale, bool):
        raise CordexError(f"--scale {scale}", "must be a number, e.g. --scale 2")
    try:
        s = float(scale)
    except (TypeError, ValueError):
        raise CordexError(f"--scale {scale!r}", "must be a number, e.g. --scale 2") from None
    if not math.isfinite(s):
        raise CordexError(f"--scale {s:g}", "must be a finite number")
    if s <= 0:
        raise CordexError(f"--scale {s:g}", "must be > 0 (it multiplies every coordinate after the --units conversion)")
    return s


def size_window(cat) -> tuple[float, float]:
    """Largest extents (metres) an imported object of category ``cat`` may have without --no-size-check."""
    lo, hi = cat.size_range
    return lo * SIZE_SLACK[0], hi * SIZE_SLACK[1]


def _choose_units(extent: float, units: str, scale: float, cat, path: str, size_check: bool = True):
    """(unit, reason, size_check record, warnings) for a mesh of largest extent ``extent`` file units.

    ``auto`` takes, among the units that give a plausible size after ``scale``, one that puts the
    object inside the category's size_range if there is one, in the order m, cm, mm, in.
    """
    lo, hi = cat.size_range
    wlo, whi = size_window(cat)
    size = {u: extent * f * scale for u, f in UNITS.items()}
    plausible = [u for u in UNITS if wlo <= size[u] <= whi]
    times = "" if scale == 1 else f" x --scale {scale:g}"
    window = f"{wlo:g}-{whi:g} m"
    warnings = []
    if units == "auto":
        if plausible:
            unit = min(plausible, key=lambda u: not (lo <= size[u] <= hi))  # first unit inside size_range, else first plausible
            others = [u for u in plausible if u != unit]
            reason = f"auto: largest extent {extent:.4g} file units{times} is {size[unit]:.4g} m read as {unit}"
            if others:
                reason += (f"; also a plausible {cat.name} size in " + ", ".join(f"{u} ({size[u]:.3g} m)" for u in others)
                           + "; pass --units to choose")
            else:
                reason += (f", the only unit giving a plausible {cat.name} size ({window}; "
                           + ", ".join(f"{u}: {size[u]:.3g} m" for u in UNITS if u != unit) + ")")
        else:
            tried = ", ".join(f"{u}: {size[u]:.3g} m" for u in UNITS)
            if size_check:
                raise CordexError(path, f"largest extent {extent:g} file units{times} fits a {cat.name} ({window}) in none of the "
                                        f"units m, cm, mm, in ({tried}); pass --units and --scale to set its size, "
                                        f"or accept it with --no-size-check")
            unit = min(UNITS, key=lambda u: abs(math.log(size[u] / math.sqrt(lo * hi))))
            reason = f"auto: no unit gives a plausible {cat.name} size ({window}; {tried}); took the closest, {unit}"
    else:
        unit = units
        reason = f"given with --units {units}"
    final = size[unit]
    ok = wlo <= final <= whi
    if not ok:
        msg = (f"mesh is {final:.4g} m long (largest extent {extent:.4g} file units read as {unit}{times}), but a {cat.name} "
               f"should be {window} long ({SIZE_SLACK[0]:g}x-{SIZE_SLACK[1]:g}x its size range {lo:g}-{hi:g} m)")
        if size_check:
            hint = [u for u in plausible if u != unit]
            more = f"; if the file is in {UNIT_NAMES[hint[0]]}, pass --units {hint[0]}" if hint else ""
            raise CordexError(path, f"{msg}{more}; set the size with --units/--scale, or accept it with --no-size-check")
        if units != "auto":  # (auto already says so in its reason)
            warnings.append(f"size check skipped (--no-size-check): {msg}")
        else:
            warnings.append(f"size check skipped (--no-size-check): {reason}")
    record = {"size_m": float(f"{final:.6g}"), "range_m": [wlo, whi], "status": "ok" if ok else "skipped"}
    return unit, reason, record, warnings


def _shells(v: np.ndarray, f: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Connected components (by shared edges) of a closed mesh: their face indices and signed volumes."""
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    comps = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(f)), min_len=1)
    comps = [np.sort(np.asarray(c, np.int64)) for c in comps]
    vols = []
    for c in comps:
        tri = v[f[c]]
        vols.append(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0))
    return comps, np.asarray(vols)


def _manifold(v: np.ndarray, f: np.ndarray, face_idx: np.ndarray, flip: bool = False):
    """The closed piece ``f[face_idx]`` as a manifold3d solid whose triangles remember their face index."""
    import manifold3d as mf

    ff = f[face_idx][:, ::-1] if flip else f[face_idx]
    used, inv = np.unique(ff, return_inverse=True)
    m = mf.Manifold(mf.Mesh64(vert_properties=np.ascontiguousarray(v[used], np.float64),
                              tri_verts=np.ascontiguousarray(inv.reshape(-1, 3), np.uint64),
                              face_id=np.ascontiguousarray(face_idx, np.uint64)))
    if m.status() != mf.Error.NoError:
        raise ValueError(f"manifold3d refuses a piece of {len(face_idx)} faces ({m.status()})")
    return m


def _merge_pieces(v, f, lab, colors):
    """Several closed pieces -> one solid. Overlapping (or touching) pieces are replaced by their
    boolean union (manifold3d, watertight), so volume and mass count overlaps once; an inner,
    inward-facing shell lying inside the others is a cavity and is kept as one; an inside-out piece
    that is not inside the others is turned outwards. Every output triangle keeps the label and
    colour of the input face it lies on (manifold3d carries the face index through the boolean).

    Returns (v, f, lab, colors, components record, repairs, warnings)."""
    comps, vols = _shells(v, f)
    record = {"pieces": len(comps), "bodies": 1, "cavities": 0, "union": False}
    if len(comps) == 1:
        return v, f, lab, colors, record, [], []
    import manifold3d as mf

    n = len(comps)
    pos = [i for i in range(n) if vols[i] > 0]
    cavities, flipped = [], []
    try:
        solid = mf.Manifold.batch_boolean([_manifold(v, f, comps[i]) for i in pos], mf.OpType.Add)
        holes = []
        for i in (i for i in range(n) if vols[i] <= 0):
            inner = _manifold(v, f, comps[i], flip=True)
            if (inner - solid).volume() <= 1e-6 * inner.volume():
                cavities.append(i)
                holes.append(inner)
            else:
                flipped.append(i)
                solid = solid + inner
        result = solid - mf.Manifold.batch_boolean(holes, mf.OpType.Add) if holes else solid
        out = result.to_mesh64()
        rv = np.asarray(out.vert_properties, np.float64)[:, :3]
        rf = np.asarray(out.tri_verts, np.int64).reshape(-1, 3)
        fid = np.asarray(out.face_id, np.int64)
        if len(fid) != len(rf) or (len(fid) and (fid.min() < 0 or fid.max() >= len(f))):
            fid = _nearest_faces(v, f, rv, rf)
    except (ValueError, RuntimeError) as e:
        record.update(bodies=len(pos))
        return v, f, lab, colors, record, [], [
            f"the mesh is {n} pieces and their union could not be computed ({e}): its volume and mass count "
            f"any overlap between pieces twice"]
    summed = float(sum(abs(vols[i]) for i in pos + flipped) - sum(abs(vols[i]) for i in cavities))
    union_vol = float(result.volume())
    r_comps, r_vols = _shells(rv, rf)
    bodies = [c for c, x in zip(r_comps, r_vols) if x > 0]
    overlap = summed - union_vol > 1e-6 * summed
    use_union = bool(flipped) or overlap or len(bodies) < len(pos) + len(flipped)
    record.update(cavities=len(cavities), overlapping=bool(overlap), summed_volume_cm3=round(summed * 1e6, 4),
                  union_volume_cm3=round(union_vol * 1e6, 4))
    repairs, warnings = [], []
    if flipped:
        repairs.append(f"turned {len(flipped)} inside-out pieces outwards")
    if use_union:
        v, f, lab, colors = rv, rf, lab[fid], colors[fid]
        record.update(union=True, bodies=len(bodies))
        what = "overlapping" if overlap else "touching"
        repairs.append(f"replaced {n - len(cavities)} {what} pieces by their watertight union "
                       f"(volume {union_vol * 1e6:.4g} cm^3; the pieces' volumes sum to {summed * 1e6:.4g} cm^3), "
                       f"so mass and inertia count every point once")
        body_vols = [x for x in r_vols if x > 0]
    else:
        record.update(bodies=len(pos))
        body_vols = [vols[i] for i in pos]
    if record["bodies"] > 1:
        share = max(body_vols) / sum(body_vols)
        warnings.append(f"the mesh is {record['bodies']} separate pieces that do not touch ({n} connected components in the file); "
                        f"it is imported as one rigid object whose largest piece holds {share:.0%} of the volume")
    return v, f, lab, colors, record, repairs, warnings


def _nearest_faces(v, f, rv, rf) -> np.ndarray:
    """For each triangle of (rv, rf), the input face whose centroid is nearest to its centroid."""
    from scipy.spatial import cKDTree

    return cKDTree(v[f].mean(1)).query(rv[rf].mean(1))[1].astype(np.int64)


def _fingers(names) -> tuple:
    """Designated finger names, checked against the hand model's finger names."""
    from ..hands.model import FINGERS

    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in FINGERS]
    if bad or not names:
        raise CordexError(f"--fingers {','.join(names)}", f"unknown finger '{bad[0] if bad else ''}' (fingers: {', '.join(FINGERS)})")
    return tuple(dict.fromkeys(names))


def _face_file(path: str, spec: str) -> np.ndarray:
    """Face indices from a ``faces:FILE`` region: a ``.npy`` integer array, or whitespace-separated integers."""
    try:
        if path.endswith(".npy"):
            idx = np.load(path, allow_pickle=False)
        else:
            with open(path) as f:
                tokens = f.read().split()
            idx = np.array([int(t) for t in tokens], np.int64)
    except ValueError as e:
        bad = str(e).split(":")[-1].strip()
        raise CordexError(f"region '{spec}'", f"{path} must hold whitespace-separated face indices (integers), found {bad}") from None
    except (OSError, EOFError) as e:
        raise CordexError(f"region '{spec}'", f"cannot read {path} ({e})") from None
    if not np.issubdtype(np.asarray(idx).dtype, np.integer):
        raise CordexError(f"region '{spec}'", f"{path} must hold integer face indices, not {np.asarray(idx).dtype}")
    return np.asarray(idx, np.int64).reshape(-1)
