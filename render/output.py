"""Display-referred values through colour-science (linear OpenEXR frames: :mod:`render.exr`).

Display profiles (:func:`display_profile` parses them; all maths is colour-science's):

``srgb``
    IEC 61966-2-1 inverse EOTF (``colour.cctf_encoding(..., function="sRGB")``); white
    luminance ``L_W`` (default 80 cd/m2) is recorded, the encoding is relative.
``bt1886[:L_W=100,L_B=0.1]``
    Rec. ITU-R BT.1886 inverse EOTF with the display's measured white and black
    luminance in cd/m2 (``colour.models.eotf_inverse_BT1886``).
``gamma:a=..,b=..,k=..,gamma=..``
    The gamma model PsychoPy fits per gun, ``L = a + (b + k V)^gamma`` (Peirce 2007,
    PsychoPy ``monitors.calibTools`` "eq. 4"); each parameter is one number or three
    ``R/G/B`` numbers separated by ``/``.  Inverted with ``colour.gamma_function``.
``lut:PATH``
    A measured LUT: a text/CSV file of rows ``V L`` or ``V R G B`` (code value in [0, 1]
    or 0..2^n-1, measured luminance), or any 1D LUT colour-science reads
    (``.spi1d``, ``.cube``, ``.csp``); interpreted as the display's EOTF (V -> L) and
    inverted with ``colour.LUT1D.invert`` / ``LUT3x1D.invert``.

A JSON file (``PATH.json`` with the same keys, e.g. ``{"profile": "gamma", "a": 0.2, ...}``)
works too.  Exposure: linear RGB is divided by the radiance of the scene's reference white
card so that the card maps to the display's white luminance (per gun for measured
profiles).  Luminance above white is clipped, and so is luminance below the display's black
level (:meth:`DisplayProfile.black_level`: e.g. a measured gamma or BT.1886 display whose
black is not 0 cd/m2 shows everything darker than its black at code 0); the fractions of
pixels clipped each way are reported separately (:class:`Clipping`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from render.errors import AvstimError
DISPLAYS = ("srgb", "bt1886", "gamma", "lut")
BITS = (8, 10, 16)


class Clipping(NamedTuple):
    """Fractions of a frame's pixels clipped by the display encoding: ``highlights`` (some gun
    above the reference white) and ``shadows`` (some gun below the display's black level,
    :meth:`DisplayProfile.black_level`, so shown at code 0 however dark it is)."""

    highlights: float
    shadows: float


# ---------------------------------------------------------------------------- display profiles
def _per_gun(value, name: str, where: str) -> np.ndarray:
    try:
        if isinstance(value, str):
            parts = [float(v) for v in value.split("/")]
        else:
            parts = [float(v) for v in np.atleast_1d(value)]
    except ValueError:
        raise AvstimError(f"display profile {where}: {name}={value!r} is not a number (or R/G/B numbers)") from None
    if len(parts) not in (1, 3) or not np.all(np.isfinite(parts)):
        raise AvstimError(f"display profile {where}: {name}={value!r}; give one number or three R/G/B numbers")
    return np.broadcast_to(np.asarray(parts, float), (3,)).copy()


@dataclass
class DisplayProfile:
    """A display's transfer function and white/black luminance (cd/m2).

    Use :func:`display_profile` to make one; :meth:`encode` maps white-relative linear RGB
    (H, W, 3) (1.0 = the reference white card) to display code values in [0, 1].
    """

    name: str
    L_W: float = 80.0
    L_B: float = 0.0
    gamma: dict = field(default_factory=dict)  # a, b, k, gamma: (3,) arrays
    lut_path: str | None = None
    _lut: object = None  # colour.LUT1D / LUT3x1D (V -> L), inverted lazily
    _lut_inv: object = None
    _L_max: np.ndarray | None = None  # per gun white luminance for gamma/lut
    _L_min: np.ndarray | None = None  # per gun black luminance for lut
    _cache: dict = field(default_factory=dict, repr=False, compare=False)  # ('levels'|'grid', bits) -> tables

    @property
    def transfer(self) -> str:
        """The video transfer tag that matches the encoding: 'srgb' or 'bt709'."""
        return "srgb" if self.name == "srgb" else "bt709"

    def spec(self) -> dict:
        """A dict that :func:`display_profile` turns back into this profile (for sidecars)."""
        if self.name == "gamma":
            return {"profile": "gamma", **{k: v.tolist() for k, v in self.gamma.items()}}
        if self.name == "lut":
            return {"profile": "lut", "lut": self.lut_path}
        return {"profile": self.name, "L_W": float(self.L_W), "L_B": float(self.L_B)}

    def describe(self) -> dict:
        d = {"profile": self.name, "L_W": float(self.L_W), "L_B": float(self.L_B)}
        if self.name == "gamma":
            d.update({k: v.tolist() for k, v in self.gamma.items()})
        if self.name == "lut":
            d["lut"] = self.lut_path
        if self._L_max is not None:
            d["L_max_per_gun"] = self._L_max.tolist()
        return d

    def black_level(self) -> np.ndarray:
        """(3,) per gun: the white-relative linear value below which the display clips to black
        (code 0): 0 for sRGB, ``L_B / L_W`` for BT.1886, the luminance at code 0 over the
        luminance at code 1 for a gamma model or a measured LUT."""
        if "black" not in self._cache:
            if self.name == "bt1886":
                black = np.full(3, self.L_B / self.L_W)
            elif self.name == "gamma":
                import colour

                g = self.gamma
                black = (g["a"] + colour.gamma_function(np.clip(g["b"], 0, None), g["gamma"])) / self._L_max
            elif self.name == "lut":
                black = np.broadcast_to(self._L_min / self._L_max, (3,)).astype(np.float64)
            else:
                black = np.zeros(3)
            self._cache["black"] = np.asarray(black, dtype=np.float64)
        return self._cache["black"]

    def encode(self, x: np.ndarray) -> tuple[np.ndarray, Clipping]:
        """(H, W, 3) white-relative linear RGB -> (code values in [0, 1], clipped fractions)."""
        import colour

        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != 3:
            raise AvstimError(f"display encoding: frame has shape {x.shape}; expected (..., 3)")
        clipped = Clipping(float(np.mean(x.max(axis=-1) > 1.0)), float(np.mean((x < self.black_level()).any(-1))))
        x = np.clip(x, 0.0, 1.0)
        if self.name == "srgb":
            v = colour.cctf_encoding(x, function="sRGB")
        elif self.name == "bt1886":
            L = np.clip(x * self.L_W, self.L_B, self.L_W)
            v = colour.models.eotf_inverse_BT1886(L, L_B=self.L_B, L_W=self.L_W)
        elif self.name == "gamma":
            g = self.gamma
            L_min = g["a"] + colour.gamma_function(np.clip(g["b"], 0, None), g["gamma"])
            L = np.clip(x * self._L_max, L_min, self._L_max)
            v = (colour.gamma_function(L - g["a"], 1.0 / g["gamma"], "Clamp") - g["b"]) / g["k"]
        elif self.name == "lut":
            if self._lut_inv is None:
                self._lut_inv = self._lut.invert()
            v = self._lut_inv.apply(np.clip(x * self._L_max, self._L_min, self._L_max))
        else:  # pragma: no cover - display_profile() only makes known names
            raise AvstimError(f"display profile {self.name!r} is not known; valid: {', '.join(DISPLAYS)}")
        v = np.asarray(v, dtype=np.float64)
        np.nan_to_num(v, copy=False, nan=0.0)
        return np.clip(v, 0.0, 1.0, out=v), clipped

    def thresholds(self, bits: int) -> np.ndarray:
        """(3, 2**bits - 1) per-gun decision levels: the smallest white-relative linear value
        whose code ``rint(encode(x) * top)`` is at least c + 1, for c = 0 .. top - 1.

        Found once per bit depth by bisection on :meth:`encode` itself (to adjacent floats),
        so :meth:`codes` (a ``searchsorted`` in these levels) gives exactly the codes of the
        colour-science transfer function, at a fraction of its cost per frame."""
        if ("levels", bits) not in self._cache:
            top = (1 << bits) - 1
            want = np.arange(1, top + 1, dtype=np.float64)[:, None]
            lo, hi = np.zeros((top, 3)), np.ones((top, 3))
            for _ in range(200):
                mid = lo + (hi - lo) * 0.5
                active = (mid > lo) & (mid < hi)
                if not active.any():
                    break
                v, _ = self.encode(mid[None])
                up = np.rint(v[0] * top) >= want
                hi = np.where(active & up, mid, hi)
                lo = np.where(active & ~up, mid, lo)
            self._cache[("levels", bits)] = np.ascontiguousarray(hi.T)
        return self._cache[("levels", bits)]

    _GRID = 1 << 16  # cells of the code lookup over [0, 1]

    def _lookup(self, bits: int):
        """Per gun, for each of ``_GRID`` equal cells of [0, 1]: the code at the cell's start,
        the first decision level above it, and whether the cell holds more than one level
        (such dense cells, e.g. near black on a pure power law, take the exact search)."""
        key = ("grid", bits)
        if key not in self._cache:
            thr, n = self.thresholds(bits), self._GRID
            start = np.arange(n, dtype=np.float64) / n
            stop = np.arange(1, n + 1, dtype=np.float64) / n
            base = np.stack([np.searchsorted(thr[g], start, side="right") for g in range(3)])
            inside = np.stack([np.searchsorted(thr[g], stop, side="left") for g in range(3)]) - base
            padded = np.concatenate([thr, np.full((3, 1), np.inf)], axis=1)
            nxt = np.take_along_axis(padded, base, axis=1)
            self._cache[key] = (base.astype(np.int32), nxt, inside > 1)
        return self._cache[key]

    def codes(self, x: np.ndarray, bits: int, *, scale: float = 1.0) -> tuple[np.ndarray, Clipping]:
        """(H, W, 3) white-relative linear RGB (times ``scale``) -> (integer code values,
        clipped fractions: :class:`Clipping`); exactly ``rint(encode(x * scale)[0] * (2**bits - 1))``
        (NaN -> 0),
        found in the decision levels of :meth:`thresholds` (a table lookup, plus a binary
        search in dense cells)."""
        x = np.asarray(x)
        if x.ndim < 1 or x.shape[-1] != 3:
            raise AvstimError(f"display encoding: frame has shape {x.shape}; expected (..., 3)")
        thr = self.thresholds(bits)
        base, nxt, dense = self._lookup(bits)
        n = self._GRID
        v = np.multiply(x.reshape(-1, 3).T, float(scale), dtype=np.float64)  # (3, P), channel-major
        peak = np.maximum(np.maximum(v[0], v[1]), v[2])
        dark = np.logical_or.reduce(v < self.black_level()[:, None], axis=0)
        pixels = max(1, v.shape[1])
        clipped = Clipping(float(np.count_nonzero(peak > 1.0)) / pixels, float(np.count_nonzero(dark)) / pixels)
        np.fmax(v, 0.0, out=v)  # NaN -> 0
        np.fmin(v, 1.0, out=v)
        cell = (v * n).astype(np.int32)
        np.minimum(cell, n - 1, out=cell)
        cell += (np.arange(3, dtype=np.int32) * n)[:, None]
        c = base.ravel()[cell]
        c += v >= nxt.ravel()[cell]
        slow = dense.ravel()[cell]
        if slow.any():
            for g in range(3):
                k = np.flatnonzero(slow[g])
                if k.size:
                    c[g, k] = np.searchsorted(thr[g], v[g, k], side="right")
        out = c.T.astype(np.uint8 if bits <= 8 else np.uint16)
        return out.reshape(x.shape), clipped


def _parse_kv(text: str, where: str) -> dict:
    out = {}
    for item in filter(None, text.split(",")):
        if "=" not in item:
            raise AvstimError(f"display profile {where}: {item!r} is not KEY=VALUE (e.g. L_W=100)")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _read_lut(path: Path, where: str):
    import colour

    if not path.is_file():
        raise AvstimError(f"display profile {where}: LUT file {path} not found; pass the measured LUT "
                          "(rows 'V L' or 'V R G B', or a .spi1d/.cube/.csp 1D LUT)")
    if path.suffix.lower() in (".csv", ".txt", ".tsv", ".dat", ""):
        try:
            rows = np.loadtxt(path, delimiter="," if path.suffix.lower() == ".csv" else None, comments="#", ndmin=2)
        except ValueError as exc:
            raise AvstimError(f"{path}: not a table of numbers ({exc}); expected rows 'V L' or 'V R G B'") from None
        if rows.shape[1] not in (2, 4) or len(rows) < 2:
            raise AvstimError(f"{path}: {rows.shape[1]} columns x {len(rows)} rows; expected >= 2 rows of 'V L' "
                              "or 'V R G B'")
        V, L = rows[:, 0], rows[:, 1:]
        if V.max() > 1.0:
            V = V / V.max()
        if np.any(np.diff(V) <= 0) or np.any(np.diff(L, axis=0) <= 0):
            raise AvstimError(f"{path}: code values and luminances must both increase monotonically")
        if L.shape[1] == 1:
            return colour.LUT1D(L[:, 0], name=path.name, domain=np.array([V[0], V[-1]])) if np.allclose(
                np.diff(V), np.diff(V)[0]) else _irregular(V, L[:, 0], path)
        if np.allclose(np.diff(V), np.diff(V)[0]):
            return colour.LUT3x1D(L, name=path.name, domain=np.array([[V[0]] * 3, [V[-1]] * 3]))
        return _irregular(V, L, path)
    try:
        lut = colour.read_LUT(str(path))
    except Exception as exc:  # noqa: BLE001 - colour raises many types for unreadable files
        raise AvstimError(f"{path}: colour-science cannot read it as a LUT ({exc})") from None
    if not isinstance(lut, (colour.LUT1D, colour.LUT3x1D)):
        raise AvstimError(f"{path}: is a {type(lut).__name__}; a display EOTF must be a 1D LUT")
    return lut


def _irregular(V, L, path):
    """Resample an irregularly sampled measurement onto a regular 1024-point LUT."""
    import colour

    grid = np.linspace(V[0], V[-1], 1024)
    if L.ndim == 1:
        return colour.LUT1D(np.interp(grid, V, L), name=path.name, domain=np.array([V[0], V[-1]]))
    table = np.stack([np.interp(grid, V, L[:, i]) for i in range(3)], -1)
    return colour.LUT3x1D(table, name=path.name, domain=np.array([[V[0]] * 3, [V[-1]] * 3]))


_NAMED_PROFILES: dict = {}


def display_profile(spec) -> DisplayProfile:
    """Parse a display profile: a :class:`DisplayProfile`, a name with ``:KEY=VALUE,...``
    options, ``lut:PATH``, a dict, or a ``.json`` file (see the module docstring).

    Profiles given as a plain name string (``"srgb"``, ``"bt1886:L_W=120"``) are made once
    per process and shared, so their decision levels (:meth:`DisplayProfile.thresholds`)
    are not recomputed per frame; file-backed profiles (LUT, JSON) are read each time."""
    if isinstance(spec, DisplayProfile):
        return spec
    if isinstance(spec, str) and not spec.lower().startswith("lut") and not spec.lower().endswith(".json"):
        if spec not in _NAMED_PROFILES:
            if len(_NAMED_PROFILES) > 32:
                _NAMED_PROFILES.clear()
            _NAMED_PROFILES[spec] = _parse_profile(spec)
        return _NAMED_PROFILES[spec]
    return _parse_profile(spec)


def _parse_profile(spec) -> DisplayProfile:
    where = repr(spec)
    if isinstance(spec, (str, os.PathLike)) and str(spec).lower().endswith(".json"):
        p = Path(spec)
        if not p.is_file():
            raise AvstimError(f"display profile {p}: file not found; pass a JSON file or one of {', '.join(DISPLAYS)}")
        try:
            spec = json.loads(p.read_text())
        except ValueError as exc:
            raise AvstimError(f"display profile {p}: not JSON ({exc})") from None
        if not isinstance(spec, dict):
            raise AvstimError(f"display profile {p}: expected a JSON object with a 'profile' key")
        if spec.get("lut") and not Path(spec["lut"]).is_absolute():
            spec["lut"] = str(p.parent / spec["lut"])
    if isinstance(spec, dict):
        opts = {k: v for k, v in spec.items() if k != "profile"}
        name = str(spec.get("profile", ""))
        if name.lower() not in DISPLAYS:
            raise AvstimError(f"display profile {where}: field 'profile' is {spec.get('profile')!r}; use one of "
                              f"{', '.join(DISPLAYS)}")
    else:
        text = str(spec)
        name, _, rest = text.partition(":")
        if name == "lut":
            opts = {"lut": rest}
        else:
            opts = _parse_kv(rest, where)
    name = name.lower()
    if name not in DISPLAYS:
        raise AvstimError(f"display profile {where} is not known; valid: srgb, bt1886[:L_W=..,L_B=..], "
                          "gamma:a=..,b=..,k=..,gamma=.., lut:PATH, or a .json file")

    def num(key, default):
        v = opts.pop(key, default)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise AvstimError(f"display profile {where}: {key}={v!r} is not a number") from None
        if not np.isfinite(v) or v < 0:
            raise AvstimError(f"display profile {where}: {key}={v!r} must be a finite number >= 0")
        return v

    if name == "srgb":
        prof = DisplayProfile("srgb", L_W=num("L_W", 80.0), L_B=num("L_B", 0.0))
    elif name == "bt1886":
        prof = DisplayProfile("bt1886", L_W=num("L_W", 100.0), L_B=num("L_B", 0.0))
        if prof.L_B >= prof.L_W:
            raise AvstimError(f"display profile {where}: L_B={prof.L_B} must be below L_W={prof.L_W}")
    elif name == "gamma":
        missing = [k for k in ("a", "b", "k", "gamma") if k not in opts]
        if missing:
            raise AvstimError(f"display profile {where}: missing {', '.join(missing)}; the PsychoPy model "
                              "L = a + (b + k V)^gamma needs a, b, k and gamma (per gun: R/G/B)")
        g = {k: _per_gun(opts.pop(k), k, where) for k in ("a", "b", "k", "gamma")}
        if np.any(g["k"] <= 0) or np.any(g["gamma"] <= 0):
            raise AvstimError(f"display profile {where}: k and gamma must be positive")
        import colour

        L_max = g["a"] + colour.gamma_function(g["b"] + g["k"], g["gamma"])
        prof = DisplayProfile("gamma", gamma=g, _L_max=L_max)
        prof.L_W, prof.L_B = float(L_max.sum()), float((g["a"] + colour.gamma_function(
            np.clip(g["b"], 0, None), g["gamma"])).sum())
    else:  # lut
        path = Path(str(opts.pop("lut", "") or ""))
        if not str(path) or str(path) == ".":
            raise AvstimError(f"display profile {where}: give the file, as lut:PATH")
        lut = _read_lut(path, where)
        table = np.asarray(lut.table, float)
        lo, hi = (table[0], table[-1]) if table.ndim == 2 else (np.full(3, table[0]), np.full(3, table[-1]))
        prof = DisplayProfile("lut", lut_path=str(path.resolve()), _lut=lut, _L_max=np.asarray(hi, float))
        prof._L_min = np.asarray(lo, float)
        prof.L_W = float(prof._L_max.sum() if table.ndim == 2 else prof._L_max[0])
        prof.L_B = float(prof._L_min.sum() if table.ndim == 2 else prof._L_min[0])
    opts.pop("L_W", None) if name in ("gamma", "lut") else None
    if opts:
        raise AvstimError(f"display profile {where}: unknown option(s) {', '.join(opts)}")
    return prof


def to_display(rgb: np.ndarray, *, white: float, display="srgb", bits: int = 8):
    """Display values from linear RGB (H, W, 3): scale so that ``white`` (the radiance of a
    reference white card) maps to display white, then the display's inverse EOTF.

    ``display``: a profile name/spec or :class:`DisplayProfile`; ``bits``: 8, 10 or 16.
    Returns (uint8 (bits=8) or uint16 array (H, W, 3), the fractions of pixels clipped at
    white and at the display's black: :class:`Clipping`).
    """
    if bits not in BITS:
        raise AvstimError(f"display bit depth {bits!r} is not supported; use one of {', '.join(map(str, BITS))}")
    if not (np.isfinite(white) and white > 0):
        raise AvstimError(f"reference white {white!r} must be a positive number")
    prof = display_profile(display)
    return prof.codes(rgb, bits, scale=1.0 / float(white))
