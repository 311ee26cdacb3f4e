"""Looking at what the framework made, in a browser, through meshcat.

:class:`SceneView` collects meshcat drawing commands: the object (functional regions green,
avoidance regions red, the rest in its own colours), the hand posed at one or many grasps (one
scene-tree node per grasp, ``/grasps/NNNN``, so the viewer's tree steps through them; coloured by
a per-grasp result when one is given), contact candidates (marker size by confidence), and the
playback of a recording (object and link poses over time) as a meshcat animation.

``show_live`` sends them to a meshcat server bound to 127.0.0.1 (unless another host is asked
for) and returns its URL; ``write_html`` writes a self-contained static page (meshcat's viewer
script inlined, commands embedded, no server and no network).

Groups (:meth:`SceneView.begin_group`) put several objects, each with its grasps, into one view
under ``/groups/<k>``; each group remembers its label, its grasps (node paths and labels) and its
framing (bounding sphere of its objects' vertices). A page of groups (or of more than one grasp)
gets a small control panel: it shows one group and one grasp at a time (the rest hidden with
meshcat ``set_property visible`` commands, the page opening in that state), "show all grasps" as
a toggle, and the camera framing the shown object (``FRAME_DISTANCE`` radii along ``VIEW_DIR``,
looking at its centre).
"""

from __future__ import annotations

import base64
import html as _html
import json
import os
from dataclasses import dataclass, field

import numpy as np

from .errors import CordexError
from .transforms import quat_to_mat

FUNCTIONAL_RGB, AVOID_RGB = (0.15, 0.8, 0.25), (0.9, 0.15, 0.15)
OK_RGB, FAIL_RGB, HAND_RGB = (0.3, 0.75, 0.35), (0.85, 0.3, 0.3), (0.72, 0.72, 0.76)
VIEW_DIR = (1.0, -1.0, 0.7)  # world (z up) direction from a framed object's centre to the camera
FRAME_DISTANCE = 2.5  # camera distance from a framed object's centre, in bounding-sphere radii
CAMERA_PATH = "/Cameras/default/rotated/<object>"


def _hex(rgb) -> int:
    r, g, b = (int(np.clip(c, 0, 1) * 255) for c in rgb)
    return (r << 16) | (g << 8) | b


def _matrix(R=None, p=None) -> np.ndarray:
    m = np.eye(4)
    if R is not None:
        m[:3, :3] = R
    if p is not None:
        m[:3, 3] = p
    return m


def _to_three(p) -> list[float]:
    """World (z up) point -> the y-up frame meshcat's camera and orbit target live in."""
    x, y, z = (float(c) for c in p)
    return [x, z, -y]


def camera_commands(center, radius: float, distance: float = FRAME_DISTANCE, direction=VIEW_DIR) -> list[dict]:
    """Meshcat commands that frame a sphere: the camera ``distance * radius`` from ``center`` along
    ``direction`` (world, z up), looking at ``center`` (a ``set_target`` command; pages of groups
    carry a handler for it)."""
    c = np.asarray(center, np.float64)
    d = np.asarray(direction, np.float64)
    eye = c + float(distance) * float(radius) * d / np.linalg.norm(d)
    return [{"type": "set_property", "path": CAMERA_PATH, "property": "position", "value": _to_three(eye)},
            {"type": "set_target", "value": _to_three(c)}]


def _visible(path: str, value: bool) -> dict:
    return {"type": "set_property", "path": path, "property": "visible", "value": bool(value)}


@dataclass
class ViewGroup:
    """Objects and their grasps shown together: its scene node ``path`` (``/groups/<k>``, or ``""``
    for the view's root), its grasps (node paths, labels) and its framing (bounding sphere)."""

    label: str
    path: str
    grasp_paths: list = field(default_factory=list)
    grasp_labels: list = field(default_factory=list)
    center: np.ndarray | None = None
    radius: float | None = None
    fixed_center: bool = False
    fixed_radius: bool = False
    _points: list = field(default_factory=list, repr=False)

    @property
    def num_grasps(self) -> int:
        return len(self.grasp_paths)

    def add_points(self, points):
        """Widen the framing to cover ``points`` (centre and radius not given to begin_group)."""
        self._points.append(np.asarray(points, np.float64).reshape(-1, 3))
        v = np.concatenate(self._points)
        if not self.fixed_center:
            self.center = 0.5 * (v.min(0) + v.max(0))
        if not self.fixed_radius:
            self.radius = float(np.linalg.norm(v - self.center, axis=1).max())

    def camera(self) -> list[dict]:
        """The commands framing this group (none while it has no framing)."""
        if self.center is None or not self.radius or self.radius <= 0:
            return []
        return camera_commands(self.center, self.radius)


class SceneView:
    """A list of meshcat commands (lowered dicts), built without a server."""

    def __init__(self, camera=(0.35, 0.25, 0.35)):
        self.commands: list[dict] = []
        self.groups: list[ViewGroup] = []  # one per begin_group, in order
        self._root = ViewGroup("scene", "")  # what lands outside any group
        self._current = self._root
        if camera is not None:  # meshcat's default camera sits far away; bring it to tool scale
            self.commands.append({"type": "set_property", "path": "/Cameras/default/rotated/<object>",
                                  "property": "position", "value": [float(c) for c in camera]})

    def _set(self, path: str, geometry, material, matrix=None):
        import meshcat.commands as mc
        import meshcat.geometry as g
        from meshcat.path import Path

        p = Path(tuple(x for x in self._full(path).split("/") if x))
        cmd = mc.SetObject(geometry, material if material is not None else g.MeshLambertMaterial(), p).lower()
        self.commands.append(self._stable_uuids(cmd))
        if matrix is not None:
            self.commands.append(mc.SetTransform(matrix, p).lower())

    def _stable_uuids(self, obj):
        """meshcat names geometries and materials by time-based UUIDs; renumber them in order of first
        use (shared ones stay shared), so the same view gives the same page."""
        import uuid

        if not hasattr(self, "_uuids"):
            self._uuids = {}
        if isinstance(obj, dict):
            return {k: self._stable_uuids(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [self._stable_uuids(v) for v in obj]
        if isinstance(obj, str) and len(obj) == 36 and obj.count("-") == 4:
            try:
                uuid.UUID(obj)
            except ValueError:
                return obj
            if obj not in self._uuids:
                self._uuids[obj] = str(uuid.uuid5(uuid.NAMESPACE_URL, f"cordex-view/{len(self._uuids)}"))
            return self._uuids[obj]
        return obj

    def begin_group(self, label: str, radius: float | None = None, center=None) -> int:
        """Start group ``k`` (returned): later add_* commands land under ``/groups/<k>/``, until
        end_group or the next begin_group. Its framing is the bounding sphere of the vertices of the
        objects added to it, unless ``center`` and/or ``radius`` are given here."""
        k = len(self.groups)
        g = ViewGroup(str(label), f"/groups/{k}", fixed_center=center is not None, fixed_radius=radius is not None)
        if center is not None:
            g.center = np.asarray(center, np.float64).reshape(3)
        if radius is not None:
            g.radius = float(radius)
        self.groups.append(g)
        self._current = g
        return k

    def end_group(self):
        """Later add_* commands land at the view's root again."""
        self._current = self._root

    def _full(self, path: str) -> str:
        path = path.strip("/")
        return f"{self._current.path.strip('/')}/{path}" if self._current.path else path

    def add_object(self, asset, path: str = "object", show_regions: bool = True):
        import meshcat.geometry as g

        colors = np.asarray(asset.face_colors, np.float64).copy()
        if show_regions:
            colors[asset.region_mask("functional")] = FUNCTIONAL_RGB
            colors[asset.region_mask("avoid")] = AVOID_RGB
        # per-vertex colours need unshared vertices: one vertex triple per face
        v = asset.vertices[asset.faces].reshape(-1, 3)
        c = np.repeat(colors, 3, axis=0)
        f = np.arange(len(v)).reshape(-1, 3)
        geom = g.TriangularMeshGeometry(v, f, color=c)
        self._set(path, geom, g.MeshLambertMaterial(vertexColors=True))
        self._current.add_points(asset.vertices)

    def add_hand(self, hand, root_pos, root_quat, q, path: str, color=HAND_RGB):
        """The hand's collision primitives at one grasp (root_quat is (w, x, y, z))."""
        import meshcat.geometry as g

        R, P = hand.fk_numpy(np.asarray(root_pos)[None], np.asarray(root_quat)[None], np.asarray(q)[None])
        mat = g.MeshLambertMaterial(color=_hex(color))
        to_y = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # meshcat cylinders run along y
        for k, geo in enumerate(hand.geoms):
            Rw = R[0, geo.link] @ geo.pose.R
            pw = R[0, geo.link] @ geo.pose.p + P[0, geo.link]
            base = f"{path}/{hand.links[geo.link].name}_{k}"
            if geo.kind in ("capsule", "cylinder"):
                r, hh = geo.size
                self._set(f"{base}/body", g.Cylinder(2 * hh, r), mat, _matrix(Rw @ to_y, pw))
                if geo.kind == "capsule":
                    for s in (-1, 1):
                        self._set(f"{base}/cap{s + 1}", g.Sphere(r), mat, _matrix(None, pw + s * hh * Rw[:, 2]))
            elif geo.kind == "box":
                self._set(base, g.Box((2 * np.asarray(geo.size)).tolist()), mat, _matrix(Rw, pw))
            else:
                self._set(base, g.Sphere(geo.size[0]), mat, _matrix(None, pw))

    def add_grasps(self, hand, root_pos, root_quat, q, ok=None, path: str = "grasps", labels=None):
        """One node per grasp (``<path>/NNNN``), recorded in the current group with its label
        (``labels[i]``, else "grasp i", ": verified" / ": failed" when ``ok`` is given)."""
        n = len(q)
        if labels is not None and len(labels) != n:
            raise CordexError("labels", f"{len(labels)} labels for {n} grasps")
        for i in range(n):
            color = HAND_RGB if ok is None else (OK_RGB if ok[i] else FAIL_RGB)
            self.add_hand(hand, root_pos[i], root_quat[i], q[i], f"{path}/{i:04d}", color)
            self._current.grasp_paths.append("/" + self._full(f"{path}/{i:04d}"))
            self._current.grasp_labels.append(str(labels[i]) if labels is not None else
                                              f"grasp {i}" + ("" if ok is None else (": verified" if ok[i] else ": failed")))

    def add_points(self, points, path: str, color=(0.1, 0.3, 0.9), sizes=None):
        """Points as small spheres (radius from ``sizes`` in metres, default 3 mm)."""
        import meshcat.geometry as g

        pts = np.asarray(points, np.float64).reshape(-1, 3)
        sizes = np.full(len(pts), 0.003) if sizes is None else np.asarray(sizes, np.float64)
        mat = g.MeshLambertMaterial(color=_hex(color))
        for i, (p, s) in enumerate(zip(pts, sizes)):
            self._set(f"{path}/{i}", g.Sphere(float(s)), mat, _matrix(None, p))

    def add_contacts(self, contact_set, path: str = "contacts"):
        palette = [(0.95, 0.6, 0.1), (0.1, 0.4, 0.95), (0.6, 0.2, 0.8), (0.1, 0.7, 0.7), (0.9, 0.3, 0.6)]
        for k, (finger, c) in enumerate(sorted(contact_set.fingers.items())):
            conf = np.asarray(c["confidence"], np.float64)
            self.add_points(c["position"], f"{path}/{finger}", palette[k % len(palette)], 0.002 + 0.004 * conf / conf.max())

    def add_recording(self, hand, recording: dict, asset=None, fps: float = 30.0):
        """Playback of a recording (``time`` (T,), ``link_pose`` (T, L, 7) pos + wxyz and
        optionally ``object_pose`` (T, 7)) as a meshcat animation of /recording."""
        import meshcat.animation as ma
        import meshcat.commands as mc

        lp = np.asarray(recording["link_pose"], np.float64)
        T = lp.shape[0]
        if lp.ndim != 3 or lp.shape[1] != hand.num_links or lp.shape[2] != 7:
            raise CordexError("recording", f"link_pose must be (T, {hand.num_links}, 7), got {lp.shape}")
        # geometry in each link's frame under /recording/<link>, animated by link transforms
        import meshcat.geometry as g

        mat = g.MeshLambertMaterial(color=_hex(HAND_RGB))
        to_y = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        for k, geo in enumerate(hand.geoms):
            base = f"recording/{hand.links[geo.link].name}/g{k}"
            if geo.kind in ("capsule", "cylinder"):
                self._set(base, g.Cylinder(2 * geo.size[1], geo.size[0]), mat, _matrix(geo.pose.R @ to_y, geo.pose.p))
            elif geo.kind == "box":
                self._set(base, g.Box((2 * np.asarray(geo.size)).tolist()), mat, _matrix(geo.pose.R, geo.pose.p))
            else:
                self._set(base, g.Sphere(geo.size[0]), mat, _matrix(None, geo.pose.p))
        if asset is not None:
            self.add_object(asset, "recording/object")
        anim = ma.Animation(default_framerate=fps)
        obj_pose = recording.get("object_pose")
        root = _Root()
        for t in range(T):
            with anim.at_frame(root, t) as frame:
                rec = frame[self._full("recording")]
                for i, l in enumerate(hand.links):
                    rec[l.name].set_transform(_matrix(quat_to_mat(lp[t, i, 3:]), lp[t, i, :3]))
                if obj_pose is not None and asset is not None:
                    op = np.asarray(obj_pose, np.float64)[t]
                    rec["object"].set_transform(_matrix(quat_to_mat(op[3:]), op[:3]))
        self.commands.append(mc.SetAnimation(anim, play=True, repetitions=1).lower())

    # ------------------------------------------------------------------ output
    def page_groups(self) -> list:
        """What a page steps through: the groups, else the view's root when it holds more than one grasp."""
        if self.groups:
            return list(self.groups)
        return [self._root] if self._root.num_grasps > 1 else []

    def page_commands(self, groups=None) -> list[dict]:
        """The commands plus the page's opening state for ``groups`` (default page_groups): every group
        but the first and every grasp but each group's first hidden (meshcat ``visible`` false), and
        the camera framing the first group."""
        groups = self.page_groups() if groups is None else groups
        extra = []
        for k, grp in enumerate(groups):
            if k and grp.path:
                extra.append(_visible(grp.path, False))
            extra += [_visible(p, False) for p in grp.grasp_paths[1:]]
        if groups:
            extra += groups[0].camera()
        return self.commands + extra

    def write_html(self, path: str, panel: bool | None = None) -> str:
        """A self-contained page: meshcat's viewer script inlined, the commands embedded. With
        ``panel`` (default: when page_groups is not empty) it opens on one group and one grasp, the
        camera framing that group, with a control panel to step through groups and grasps."""
        import meshcat
        import umsgpack

        groups = self.page_groups()
        if panel and not groups:
            groups = [self._root]
        elif panel is False:
            groups = []
        js = os.path.join(os.path.dirname(meshcat.__file__), "viewer", "dist", "main.min.js")
        with open(js) as f:
            main_js = f.read()
        cmds = "\n".join(
            "viewer.handle_command_bytearray(Uint8Array.from(atob(\"%s\"), c => c.charCodeAt(0)));"
            % base64.b64encode(umsgpack.packb(c)).decode("ascii") for c in self.page_commands(groups))
        if not groups:
            html = ("<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>cordex-warp</title>"
                    "<style>body{margin:0} #meshcat-pane{width:100vw;height:100vh;overflow:hidden}</style></head>"
                    "<body><div id=\"meshcat-pane\"></div>\n<script>\n" + main_js + "\n</script>\n<script>\n"
                    "var viewer = new MeshCat.Viewer(document.getElementById(\"meshcat-pane\"));\n" + cmds + "\n</script></body></html>\n")
        else:
            data = {"groups": [{"label": g.label, "path": g.path, "grasps": g.grasp_paths, "labels": g.grasp_labels,
                                "camera": g.camera()} for g in groups]}
            data_json = json.dumps(data).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            options = "".join(f"<option value=\"{k}\">{_html.escape(g.label)}</option>" for k, g in enumerate(groups))
            html = ("<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>cordex-warp</title>"
                    "<style>body{margin:0} #meshcat-pane{width:100vw;height:100vh;overflow:hidden}" + _PANEL_CSS + "</style></head>"
                    "<body><div id=\"meshcat-pane\"></div>\n" + _PANEL_HTML.replace("{options}", options).replace(
                        "{multi}", "" if len(groups) > 1 else " style=\"display:none\"")
                    + "\n<script type=\"application/json\" id=\"cordex-data\">" + data_json + "</script>\n"
                    "<script>\n" + main_js + "\n</script>\n<script>\n"
                    "var viewer = new MeshCat.Viewer(document.getElementById(\"meshcat-pane\"));\n" + _TARGET_JS + "\n"
                    + cmds + "\n</script>\n<script>\n" + _PANEL_JS + "\n</script></body></html>\n")
        from .hands.formats import write_text_atomic

        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        write_text_atomic(path, html)
        return path

    def show_live(self, host: str = "127.0.0.1", port: int | None = None):
        """Send the scene to a new meshcat server (bound to ``host``); returns (visualizer, url)."""
        vis = _visualizer_at(host, port)
        for c in self.commands:
            vis.window.send(_Lowered(c))
        return vis, vis.url()


# the control panel of a page of groups: plain HTML/JS driving meshcat through viewer.handle_command
_PANEL_CSS = ("#cordex-panel{position:fixed;top:8px;left:8px;z-index:10;background:rgba(255,255,255,.9);color:#222;"
              "font:13px/1.5 sans-serif;padding:6px 9px;border-radius:5px;box-shadow:0 1px 4px rgba(0,0,0,.3);"
              "user-select:none}#cordex-panel button{min-width:26px}#cordex-panel select{max-width:220px}"
              "#cx-grasp{display:inline-block;min-width:150px;text-align:center}")
_PANEL_HTML = ("<div id=\"cordex-panel\">"
               "<div{multi}>object <button id=\"cx-gprev\" title=\"previous object (up)\">&lsaquo;</button> "
               "<select id=\"cx-group\">{options}</select> "
               "<button id=\"cx-gnext\" title=\"next object (down)\">&rsaquo;</button></div>"
               "<div>grasp <button id=\"cx-prev\" title=\"previous grasp (left)\">&lsaquo;</button> "
               "<span id=\"cx-grasp\"></span> <button id=\"cx-next\" title=\"next grasp (right)\">&rsaquo;</button></div>"
               "<div><label><input type=\"checkbox\" id=\"cx-all\"> show all grasps</label></div></div>")
# meshcat 0.3's viewer has no "set_target" command: handle it (the orbit target, in the camera's y-up frame)
_TARGET_JS = """(function () {
  var base = viewer.handle_command.bind(viewer);
  viewer.handle_command = function (cmd) {
    if (cmd.type === "set_target") {
      viewer.controls.target.set(cmd.value[0], cmd.value[1], cmd.value[2]);
      viewer.controls.update();
      viewer.set_dirty();
    } else {
      base(cmd);
    }
  };
})();"""
_PANEL_JS = """(function () {
  var G = JSON.parse(document.getElementById("cordex-data").textContent).groups;
  var st = {g: 0, i: 0, all: false};
  var sel = document.getElementById("cx-group"), lab = document.getElementById("cx-grasp");
  var all = document.getElementById("cx-all");
  function send(c) { viewer.handle_command(c); }
  function vis(p, v) { if (p) send({type: "set_property", path: p, property: "visible", value: v}); }
  function show(g, i, cam) {
    g = ((g % G.length) + G.length) % G.length;
    var grp = G[g], n = grp.grasps.length;
    i = n ? ((i % n) + n) % n : 0;
    G.forEach(function (o, k) { vis(o.path, k === g); });
    grp.grasps.forEach(function (p, j) { vis(p, st.all || j === i); });
    if (cam) grp.camera.forEach(send);
    st.g = g; st.i = i; sel.value = String(g);
    lab.textContent = !n ? "none" : st.all ? "all " + n : (i + 1) + "/" + n + " \\u00b7 " + grp.labels[i];
  }
  sel.onchange = function () { show(+sel.value, 0, true); sel.blur(); };
  document.getElementById("cx-gprev").onclick = function () { show(st.g - 1, 0, true); };
  document.getElementById("cx-gnext").onclick = function () { show(st.g + 1, 0, true); };
  document.getElementById("cx-prev").onclick = function () { show(st.g, st.i - 1, false); };
  document.getElementById("cx-next").onclick = function () { show(st.g, st.i + 1, false); };
  all.onchange = function () { st.all = all.checked; show(st.g, st.i, false); };
  document.addEventListener("keydown", function (e) {
    var t = e.target && e.target.tagName;
    if (t === "SELECT" || t === "TEXTAREA" || (t === "INPUT" && e.target.type !== "checkbox")) return;
    var k = {ArrowLeft: [0, -1], ArrowRight: [0, 1], ArrowUp: [-1, 0], ArrowDown: [1, 0]}[e.key];
    if (!k) return;
    e.preventDefault();
    if (k[0]) show(st.g + k[0], 0, true); else show(st.g, st.i + k[1], false);
  });
  show(0, 0, false);
})();"""


class _Root:
    """Stands in for a Visualizer where meshcat's animation API only needs a root path."""

    def __init__(self):
        from meshcat.path import Path

        self.path = Path()


class _Lowered:
    """A pre-lowered meshcat command, for Visualizer.window.send."""

    def __init__(self, d):
        self.d = d

    def lower(self):
        return self.d


_SERVERS: list = []


def _visualizer_at(host, port):
    """Start :mod:`cordex_warp.meshcat_server` bound to ``host`` and connect a Visualizer to it."""
    import atexit
    import subprocess
    import sys

    import meshcat

    args = [sys.executable, "-u", "-m", "cordex_warp.meshcat_server", "--host", host]
    if port is not None:
        args += ["--port", str(port)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    atexit.register(proc.kill)
    zmq_url = None
    for line in proc.stdout:
        if line.startswith("zmq_url="):
            zmq_url = line.strip().split("=", 1)[1]
        elif line.startswith("web_url=") and zmq_url:
            _SERVERS.append(proc)  # kept (and killed at exit) while this process lives
            return meshcat.Visualizer(zmq_url=zmq_url)
    raise CordexError(f"--host {host}", "the meshcat server did not start")


# ----------------------------------------------------------------------------------- loading
def _layer_kind(path: str):
    """(layer, cordex:kind of its default prim) read from the file's own layer, without composing
    it (so a scene whose referenced assets are missing is named by us, not by USD's warnings)."""
    from .scenes.usd_io import open_layer

    layer = open_layer(path)
    spec = layer.GetPrimAtPath(f"/{layer.defaultPrim}") if layer.defaultPrim else None
    attr = spec.attributes.get("cordex:kind") if spec else None
    return layer, (attr.default if attr is not None else None)


def _scene_refs(path: str):
    """(object path, hand path, root pose 7, q) of a cordex grasp scene."""
    layer, kind = _layer_kind(path)
    if kind != "grasp_scene":
        raise CordexError(path, f"is not a cordex grasp scene (cordex:kind = {kind!r})")
    folder = os.path.dirname(os.path.abspath(path))
    out = []
    for prim_path in ("/World/Object", "/World/Hand"):
        spec = layer.GetPrimAtPath(prim_path)
        refs = spec.referenceList if spec else None
        items = (list(refs.prependedItems) + list(refs.explicitItems)) if refs else []
        if not items:
            raise CordexError(f"{path}:{prim_path}", "has no asset reference")
        asset = items[0].assetPath
        full = asset if os.path.isabs(asset) else os.path.normpath(os.path.join(folder, asset))
        if not os.path.isfile(full):
            raise CordexError(f"{path}:{prim_path}", f"references a missing file '{asset}'")
        out.append(full)
    hand = layer.GetPrimAtPath("/World/Hand")

    def value(name):
        a = hand.attributes.get(name)
        return a.default if a is not None else None

    t, o, q = value("xformOp:translate"), value("xformOp:orient"), value("cordex:q")
    if t is None or o is None or q is None:
        raise CordexError(f"{path}:/World/Hand", "missing the grasp pose (xformOp:translate/orient, cordex:q)")
    pose = np.array([*t, o.GetReal(), *o.GetImaginary()], np.float64)
    return out[0], out[1], pose, np.asarray(q, np.float64)

def build_view(target: str, grasps: str | None = None, contacts: str | None = None, results: str | None = None,
               recording: str | None = None, indices=None, hand: str | None = None, clamp: bool = False,
               warn=None) -> SceneView:
    """A SceneView for an object USD, a grasp set (.npz), a grasp scene USD, or a recording."""
    from .hands import load_hand
    from .scenes.object_usd import read_object_usd

    view = SceneView()
    shown = []  # the names of the objects shown (contacts must be for one of them)
    ext = os.path.splitext(target)[1].lower()
    if not os.path.exists(target):
        raise CordexError(target, "no such file")
    if ext == ".npz" and grasps is None and recording is None:
        is_grasps = "meta" in _load_npz(target, "grasp set or recording")
        grasps = target if is_grasps else None
        recording = None if is_grasps else target
        target = None
    if target is not None and ext not in (".usd", ".usda", ".usdc", ".npz"):
        raise CordexError(target, "not something to show: give an object or scene USD, a grasp set or a recording (.npz)")
    if target is not None and ext in (".usd", ".usda", ".usdc"):
        _, kind = _layer_kind(target)
        if kind == "grasp_scene":
            obj_path, hand_path, pose, q = _scene_refs(target)
            a = read_object_usd(obj_path)
            view.add_object(a)
            shown.append(a.name)
            view.add_grasps(load_hand(hand_path), pose[None, :3], pose[None, 3:], q[None])
        else:
            a = read_object_usd(target)
            view.add_object(a)
            shown.append(a.name)
    if grasps is not None:
        from .grasps import GraspSet

        gs = GraspSet.load(grasps)
        if len(gs) == 0:
            raise CordexError(grasps, "holds no grasps")
        arr = gs.arrays
        h = load_hand(hand or gs.hand)
        if h.dof != arr["q"].shape[1]:
            raise CordexError(grasps, f"grasps have {arr['q'].shape[1]} joints, hand '{h.name}' has {h.dof}")
        gs = gs.within_limits(h, grasps, clamp, warn)
        arr = gs.arrays
        sel = np.arange(len(gs)) if indices is None else np.asarray(indices)
        if sel.size and (sel.min() < 0 or sel.max() >= len(gs)):
            raise CordexError(f"--index {sel.tolist()}", f"out of range: the grasp set holds {len(gs)} grasps")
        if target is not None:  # grasps shown on the object TARGET: only its own
            name = read_object_usd(target).name
            mine = set(gs.of_object(name).tolist()) if name in gs.object_ids else set()
            if not mine or (indices is not None and not set(sel.tolist()) <= mine):
                raise CordexError(grasps, f"holds no grasps of '{name}'{' among --index' if mine else ''} "
                                          f"(its objects: {', '.join(gs.object_ids)})")
            if indices is None:
                sel = np.array(sorted(mine))
        ok = fail = None
        if results is not None:
            from .verify import VerifyResults

            res = VerifyResults.load(results).check_for(grasps, results)
            if len(res) != len(gs):
                raise CordexError(results, f"has {len(res)} results for {len(gs)} grasps")
            ok, fail = res.arrays["success"].astype(bool), res.arrays["failure"]
        if target is None:  # one group per object: its grasps, one at a time
            for o in sorted(set(int(arr["object_index"][i]) for i in sel)):
                mine = sel[arr["object_index"][sel] == o]
                entry = gs.meta["objects"][o]
                view.begin_group(entry["id"])
                view.add_object(read_object_usd(entry["path"]), f"object_{o}")
                shown.append(entry["id"])
                labels = [f"grasp {i}" + ("" if ok is None else (": verified" if ok[i] else f": {fail[i] or 'failed'}")) for i in mine]
                view.add_grasps(h, arr["root_pos"][mine], arr["root_quat"][mine], arr["q"][mine],
                                None if ok is None else ok[mine], labels=labels)
            view.end_group()
        else:
            view.add_grasps(h, arr["root_pos"][sel], arr["root_quat"][sel], arr["q"][sel], None if ok is None else ok[sel])
    if contacts is not None:
        from .contacts import ContactSet

        view.add_contacts(ContactSet.load(contacts).check_object(shown, contacts))
    if recording is not None:
        rec = _load_npz(recording, "recording")
        if "link_pose" not in rec:
            raise CordexError(recording, "not a recording (needs link_pose (T, L, 7))")
        h = load_hand(hand or str(rec.get("hand", "")) or "inspire")
        asset = None
        if "object" in rec:  # path relative to the recording (cordex verify --record)
            obj = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(recording)), str(rec["object"])))
            asset = read_object_usd(obj)
        try:
            view.add_recording(h, rec, asset)
        except CordexError as e:
            raise CordexError(recording, e.problem) from None
    if not view.commands:
        raise CordexError(str(target), "nothing to show")
    return view


def _load_npz(path: str, what: str) -> dict:
    if not os.path.isfile(path):
        raise CordexError(path, "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # not an npz, truncated, pickled objects
        raise CordexError(path, f"not a readable {what} ({str(e).splitlines()[0][:120]})") from None


def show_grasps(hand, asset, root_pos, root_quat, q, ok=None, html: str | None = None, host: str = "127.0.0.1"):
    """Notebook API: show grasps of ``hand`` on ``asset``; writes ``html`` or returns (vis, url)."""
    view = SceneView()
    view.add_object(asset)
    view.add_grasps(hand, np.asarray(root_pos).reshape(-1, 3), np.asarray(root_quat).reshape(-1, 4),
                    np.asarray(q).reshape(len(np.asarray(root_pos).reshape(-1, 3)), -1), ok)
    return view.write_html(html) if html else view.show_live(host)
