"""Shared USD plumbing: stage creation with cordex's units, atomic saving, safe opening."""

from __future__ import annotations

import os

import numpy as np

from ..errors import CordexError

SCHEMA_VERSION = 1


def _pxr():
    try:
        import newton_usd_schemas  # noqa: F401  (registers Newton's schemas before the registry is used)
    except ImportError:  # pragma: no cover - optional
        pass
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

    return Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt


def prim_name(name: str) -> str:
    """A valid USD prim name for ``name`` (other characters become '_')."""
    out = "".join(c if (c.isalnum() or c == "_") else "_" for c in name)
    return out if out and not out[0].isdigit() else f"_{out}"


def _units(stage):
    """Metres, kilograms, Z up: cordex's units on every stage it writes."""
    _, _, _, UsdGeom, UsdPhysics, _ = _pxr()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    return stage


def new_stage():
    """An in-memory stage in metres / kilograms, Z up."""
    _, _, Usd, _, _, _ = _pxr()
    return _units(Usd.Stage.CreateInMemory())


def _temp_usd_path(path: str) -> str:
    """A temporary file name beside ``path`` (same folder, same USD extension); makes the folder."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    base, ext = os.path.splitext(os.path.basename(path))
    if ext not in (".usd", ".usda", ".usdc"):
        raise CordexError(path, "USD output must end in .usd, .usda or .usdc")
    return os.path.join(folder, f".{base}.tmp{os.getpid()}{ext}")


def new_stage_at(path: str):
    """A stage created on disk beside ``path`` (a temporary name), so that relative references
    resolve while authoring; finish it with :func:`commit_stage`."""
    _, _, Usd, _, _, _ = _pxr()
    tmp = _temp_usd_path(path)
    try:
        return _units(Usd.Stage.CreateNew(tmp)), tmp
    except BaseException:  # the new layer could not be written (disk full): leave no temporary file
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def commit_stage(stage, tmp: str, path: str):
    try:
        stage.GetRootLayer().Save()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_stage(stage, path: str):
    """Write ``stage`` to ``path`` atomically (a temporary file in the same folder, then rename)."""
    path = os.fspath(path)
    tmp = _temp_usd_path(path)
    try:
        if not stage.GetRootLayer().Export(tmp):
            raise CordexError(path, "USD could not write the file")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _open_usd(path: str, opener):
    try:
        opened = opener(path)
    except Exception as e:  # pxr.Tf.ErrorException
        raise CordexError(path, f"not a readable USD file ({str(e).strip().splitlines()[-1][:200]})") from None
    if opened is None:
        raise CordexError(path, "not a readable USD file")
    return opened


def open_stage(path: str):
    """Open a USD file, turning USD's exceptions into a CordexError that names the file."""
    _, _, Usd, _, _, _ = _pxr()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CordexError(path, "no such file")
    return _open_usd(path, Usd.Stage.Open)


def open_layer(path: str):
    """The file's own layer, not composed (its references are not followed), or a CordexError naming it."""
    from pxr import Sdf

    return _open_usd(os.fspath(path), Sdf.Layer.FindOrOpen)


def default_prim(stage, path: str, kind: str):
    prim = stage.GetDefaultPrim()
    if not prim or not prim.IsValid():
        raise CordexError(path, "USD file has no default prim")
    got = get_attr(prim, "cordex:kind")
    if got != kind:
        raise CordexError(f"{path}:{prim.GetPath()}", f"is not a cordex {kind} (cordex:kind = {got!r})")
    version = get_attr(prim, "cordex:schemaVersion")
    if version is None or int(version) > SCHEMA_VERSION:
        raise CordexError(f"{path}:{prim.GetPath()}", f"unsupported cordex schema version {version!r}")
    return prim


def principal_inertia(inertia) -> tuple[np.ndarray, np.ndarray]:
    """``(diagonalInertia, principalAxes)`` for ``physics:diagonalInertia`` / ``physics:principalAxes``.

    ``inertia`` is either the diagonal of a tensor already expressed in the body frame (shape (3,)):
    its axes are the identity quaternion; or a full symmetric 3x3 tensor: its eigen-decomposition,
    with the eigenvector frame made right-handed and written as a unit (w, x, y, z) quaternion,
    w >= 0. USD's validators (usdPhysicsValidators:RigidBodyChecker) require both attributes
    together, a unit quaternion and a positive diagonal: entries are clamped to 1e-12.
    """
    inertia = np.asarray(inertia, dtype=np.float64)
    if inertia.shape == (3,):
        diag, quat = inertia, np.array([1.0, 0.0, 0.0, 0.0])
    elif inertia.shape == (3, 3):
        from ..transforms import mat_to_quat

        diag, axes = np.linalg.eigh(inertia)
        if np.linalg.det(axes) < 0:
            axes[:, 0] *= -1
        quat = mat_to_quat(axes)
    else:
        raise CordexError("inertia", f"expected a (3,) diagonal or a (3, 3) tensor, got shape {inertia.shape}")
    if not (np.all(np.isfinite(diag)) and np.all(np.isfinite(quat))):
        raise CordexError("inertia", "NaN or infinite values")
    return np.maximum(diag, 1e-12), quat


def author_inertia(mass_api, inertia):
    """Author ``physics:diagonalInertia`` and ``physics:principalAxes`` (always both) on a MassAPI."""
    Gf = _pxr()[0]
    diag, quat = principal_inertia(inertia)
    mass_api.CreateDiagonalInertiaAttr(Gf.Vec3f(*diag.tolist()))
    mass_api.CreatePrincipalAxesAttr(Gf.Quatf(*quat.tolist()))


def set_attr(prim, name: str, type_name: str, value):
    """Create (custom) and set an attribute; ``type_name`` is an Sdf.ValueTypeNames member name."""
    _, Sdf, _, _, _, Vt = _pxr()
    vt = getattr(Sdf.ValueTypeNames, type_name)
    attr = prim.CreateAttribute(name, vt, custom=True)
    if isinstance(value, np.ndarray):
        value = _to_vt(Vt, type_name, value)
    attr.Set(value)
    return attr


def _to_vt(Vt, type_name: str, value: np.ndarray):
    table = {
        "Point3fArray": Vt.Vec3fArray, "Vector3fArray": Vt.Vec3fArray, "Float3Array": Vt.Vec3fArray,
        "Color3fArray": Vt.Vec3fArray, "Normal3fArray": Vt.Vec3fArray,
        "Point3dArray": Vt.Vec3dArray, "Double3Array": Vt.Vec3dArray, "Vector3dArray": Vt.Vec3dArray,
        "DoubleArray": Vt.DoubleArray, "FloatArray": Vt.FloatArray, "IntArray": Vt.IntArray,
    }
    if type_name in table:
        return table[type_name].FromNumpy(np.ascontiguousarray(value))
    return value


def get_attr(prim, name: str, default=None):
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        return default
    return attr.Get()


def get_array(prim, name: str, dtype=np.float64, where: str = "", required: bool = True):
    v = get_attr(prim, name)
    if v is None:
        if required:
            raise CordexError(f"{where or prim.GetPath()}", f"missing attribute '{name}'")
        return None
    return np.array(v, dtype=dtype)
