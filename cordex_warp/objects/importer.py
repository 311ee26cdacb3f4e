"""Turn a user's mesh (OBJ, STL, PLY, GLB/GLTF, OFF) into a cordex object asset.

Region specs select faces of the input mesh, in the file's own coordinates and units::

    [NAME=]box:xmin,ymin,zmin,xmax,ymax,zmax   faces whose centroid lies in the box
    [NAME=]sphere:x,y,z,r                      faces whose centroid lies in the ball
    [NAME=]plane:nx,ny,nz,d                    faces whose centroid c has n.c > d
    [NAME=]faces:0,5,7-12  or  faces:FILE      explicit face indices (FILE: .npy or text)
    [NAME=]group:NAME                          a named sub-mesh of a GLB/OBJ scene

Functional regions are named ``functional_<NAME>`` and avoidance regions ``avoid_<NAME>``.
The mesh is repaired where that is safe (duplicate vertices, degenerate and duplicate faces,
inconsistent winding, small holes) and rejected with the reason otherwise (non-manifold edges,
holes that cannot be filled, NaN coordinates, a size that does not fit the category in any unit).
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import CordexError
from .asset import ObjectAsset, resolve_category
from .categories import CATEGORIES

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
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
                collision: str = "coacd", threshold: float = 0.05, center: bool = True) -> ObjectAsset:
    category = resolve_category(category)
    cat = CATEGORIES[category]
    if not functional:
        raise CordexError(path, "need at least one --functional region")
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
    scale = _choose_scale(work.extents.max(), units, cat, path)
    verts = np.asarray(work.vertices, np.float64) * scale
    offset = -0.5 * (verts.min(0) + verts.max(0)) if center else np.zeros(3)
    verts = verts + offset
    faces = np.asarray(work.faces, np.int64)
    face_colors = np.tile(BODY_COLOR, (len(faces), 1))
    if colors is not None and "color" in work.face_attributes and len(work.face_attributes["color"]) == len(faces):
        face_colors = np.asarray(work.face_attributes["color"], np.float64)
    regions = {}
    for k, rn in enumerate(region_names, start=1):
        idx = np.nonzero(lab == k)[0]
        if len(idx) == 0:
            raise CordexError(f"region '{rn}'", "lost all its faces during mesh repair")
        regions[rn] = idx
        if colors is None:
            face_colors[idx] = FUNCTIONAL_COLOR if rn.startswith("functional") else AVOID_COLOR
    pieces = _decompose(verts, faces, collision, threshold)
    asset = ObjectAsset(
        name=name or os.path.splitext(os.path.basename(path))[0], category=category, vertices=verts, faces=faces,
        face_colors=face_colors, regions=regions, collision=pieces,
        designated_fingers=_fingers(fingers) if fingers else cat.designated_fingers,
        metadata={"generator": "import", "source": os.path.basename(path), "units": units, "scale": scale,
                  "origin_offset": offset.tolist(), "repairs": repairs, "collision": collision,
                  "region_specs": {"functional": list(functional), "avoid": list(avoid)},
                  "density": density or cat.density},
    )
    asset.compute_mass_properties(density or cat.density)
    return asset.validate(path)


def _choose_scale(extent: float, units: str, cat, path: str) -> float:
    lo, hi = cat.size_range
    if units == "auto":
        for _u, s in UNITS.items():
            if lo * 0.5 <= extent * s <= hi * 2:
                return s
        raise CordexError(path, f"largest extent {extent:g} fits a {cat.name} ({lo}-{hi} m) in none of the units m, cm, mm, in")
    if units not in UNITS:
        raise CordexError(f"--units {units}", f"choose one of {', '.join(UNITS)} or auto")
    size = extent * UNITS[units]
    if not (lo * 0.5 <= size <= hi * 2):
        hint = [u for u, s in UNITS.items() if lo * 0.5 <= extent * s <= hi * 2]
        more = f"; if the file is in {hint[0]}, pass --units {hint[0]}" if hint else ""
        raise CordexError(path, f"mesh is {size:g} m long, but a {cat.name} is {lo}-{hi} m{more}")
    return UNITS[units]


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
