"""cordex-warp: functional dexterous grasps from one human demonstration, on Warp and Newton.

Stages (one module each): ``objects`` (generate / import), ``hands`` (models, FK), and the USD
asset format in ``cordex_warp.scenes``. Batched kernels live in ``cordex_warp.kernels``.
Conventions: metres, kilograms, radians; quaternions (w, x, y, z); Z up.
"""

try:  # Newton's USD schemas must be registered before USD's schema registry is first used
    import newton_usd_schemas  # noqa: F401
except ImportError:  # pragma: no cover
    pass

from .errors import CordexError

__version__ = "0.1.0"

__all__ = ["CordexError", "__version__"]
