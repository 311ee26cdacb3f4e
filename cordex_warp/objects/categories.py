"""Procedural generators for the nine CorDex categories.

Canonical frame of every object: metres, +Z up, +X the "working" direction (drill bit, nozzle,
hammer face), origin at the centre of the axis-aligned bounding box. Each generator draws its
shape parameters from documented uniform ranges through :class:`Params` (so
``cordex objects categories`` can list every range) and returns convex :class:`~.parts.Part`s with
region labels: ``functional_*`` (what the designated fingers must touch) and ``avoid_*`` (what
the hand must not touch).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .parts import Part, box, ellipsoid, frustum, rot, rounded_box

METAL = (0.72, 0.72, 0.75)
BLACK = (0.08, 0.08, 0.09)
PLASTICS = [(0.85, 0.15, 0.12), (0.95, 0.65, 0.05), (0.1, 0.35, 0.75), (0.15, 0.6, 0.25), (0.9, 0.9, 0.88),
            (0.55, 0.2, 0.6), (0.2, 0.2, 0.22), (0.95, 0.45, 0.6), (0.3, 0.7, 0.8), (0.7, 0.5, 0.3)]


class Params:
    """Draws named parameters from uniform ranges and records both (for metadata and docs)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.values: dict[str, float | list] = {}
        self.ranges: dict[str, tuple] = {}

    def u(self, name: str, lo: float, hi: float) -> float:
        v = float(self.rng.uniform(lo, hi))
        self.values[name], self.ranges[name] = v, (lo, hi)
        return v

    def color(self, name: str, palette=PLASTICS) -> tuple:
        i = int(self.rng.integers(len(palette)))
        jitter = self.rng.uniform(-0.05, 0.05, 3)
        c = tuple(float(x) for x in np.clip(np.asarray(palette[i]) + jitter, 0, 1))
        self.values[name], self.ranges[name] = list(c), ("palette", len(palette))
        return c


@dataclass
class Category:
    name: str
    generate: Callable[[Params], list[Part]]
    designated_fingers: tuple[str, ...]
    density: float  # kg/m^3, effective (hollow tools are lighter than solid ones)
    size_range: tuple[float, float]  # plausible largest extent in metres (import sanity check)
    description: str
    regions: tuple[str, ...] = field(default=())


def _handle_parts(P: Params, top, hl, hd, hw, tilt, color, grip_round=0.008):
    """A grip hanging from ``top`` (inside the body), tilted back by ``tilt`` about y."""
    R = rot([0, 1, 0], tilt)
    d = R @ np.array([0, 0, -1.0])
    center = np.asarray(top) + d * hl / 2
    return R, d, Part("handle", rounded_box(center, (hd / 2, hw / 2, hl / 2 + 0.005), grip_round, R), None, color)


def drill(P: Params) -> list[Part]:
    L, H, W = P.u("body_length", 0.14, 0.24), P.u("body_height", 0.05, 0.075), P.u("body_width", 0.045, 0.065)
    body_c = P.color("body_color")
    parts = [Part("body", rounded_box((0, 0, 0), (L / 2, W / 2, H / 2), P.u("body_rounding", 0.008, 0.02)), None, body_c)]
    cl, cr = P.u("chuck_length", 0.03, 0.05), min(P.u("chuck_radius", 0.016, 0.024), 0.45 * H)
    parts.append(Part("chuck", frustum((L / 2 - 0.005, 0, 0), (L / 2 + cl, 0, 0), cr, 0.7 * cr), None, BLACK))
    bl, br = P.u("bit_length", 0.04, 0.09), P.u("bit_radius", 0.003, 0.005)
    parts.append(Part("bit", frustum((L / 2 + cl - 0.003, 0, 0), (L / 2 + cl + bl, 0, 0), br, 0.8 * br), "avoid_bit", METAL))
    hl, hd, hw = P.u("handle_length", 0.09, 0.13), P.u("handle_depth", 0.032, 0.045), P.u("handle_width", 0.028, 0.038)
    tilt = P.u("handle_tilt", 0.0, 0.3)
    hx = -L / 2 + hd / 2 + 0.01 + P.u("handle_position", 0.1, 0.6) * (L - hd - 0.05)
    top = np.array([hx, 0, -H / 2 + 0.01])
    R, d, handle = _handle_parts(P, top, hl, hd, hw, tilt, body_c)
    parts.append(handle)
    bx, by, bz = P.u("battery_length", 0.07, 0.1), P.u("battery_width", 0.055, 0.075), P.u("battery_height", 0.025, 0.04)
    bc = top + d * hl + np.array([0, 0, -bz / 2 + 0.004])
    parts.append(Part("battery", rounded_box(bc, (bx / 2, by / 2, bz / 2), 0.006), None, BLACK))
    tx, tw, th = P.u("trigger_depth", 0.012, 0.02), P.u("trigger_width", 0.01, 0.016), P.u("trigger_height", 0.018, 0.028)
    tc = top + d * (0.014 + th / 2) + R @ np.array([hd / 2 + tx / 2 - 0.003, 0, 0])
    parts.append(Part("trigger", rounded_box(tc, (tx / 2, tw / 2, th / 2), 0.003, R), "functional_trigger", P.color("trigger_color", [BLACK, (0.8, 0.1, 0.1), (0.9, 0.6, 0.1)])))
    return parts


def pipette(P: Params) -> list[Part]:
    r, bh, sq = P.u("body_radius", 0.011, 0.017), P.u("body_height", 0.11, 0.16), P.u("body_squash", 0.75, 1.0)
    c = P.color("body_color")
    parts = [Part("body", frustum((0, 0, 0), (0, 0, bh), 0.85 * r, r, squash=sq), None, c),
             Part("cap", frustum((0, 0, bh - 0.001), (0, 0, bh + 0.01), r, 0.7 * r, squash=sq), None, c)]
    hook_len, zh = P.u("hook_length", 0.012, 0.02), bh - P.u("hook_drop", 0.02, 0.035)
    parts.append(Part("finger_hook", rounded_box((-r - hook_len / 2 + 0.004, 0, zh), (hook_len / 2, 0.006, 0.004), 0.002), None, c))
    rod, rr = P.u("rod_length", 0.012, 0.025), P.u("rod_radius", 0.0035, 0.005)
    parts.append(Part("rod", frustum((0, 0, bh + 0.008), (0, 0, bh + 0.01 + rod), rr, rr), None, (0.85, 0.85, 0.85)))
    bt, rb = P.u("button_height", 0.006, 0.01), P.u("button_radius", 0.007, 0.011)
    top = bh + 0.01 + rod
    parts.append(Part("button", frustum((0, 0, top - 0.001), (0, 0, top + bt), rb, 0.9 * rb), "functional_plunger", P.color("button_color")))
    sl = P.u("shaft_length", 0.035, 0.06)
    parts.append(Part("shaft", frustum((0, 0, 0.002), (0, 0, -sl), 0.65 * r, 0.3 * r), None, c))
    tl = P.u("tip_length", 0.02, 0.04)
    parts.append(Part("tip", frustum((0, 0, -sl + 0.002), (0, 0, -sl - tl), 0.27 * r, 0.0008, segments=24), "avoid_tip", (0.92, 0.92, 0.8)))
    return parts


def stapler(P: Params) -> list[Part]:
    L, W, Hb = P.u("length", 0.12, 0.19), P.u("width", 0.028, 0.045), P.u("base_height", 0.01, 0.018)
    g, Ha, La = P.u("gap", 0.006, 0.012), P.u("arm_height", 0.014, 0.022), P.u("arm_fraction", 0.85, 0.98) * L
    c = P.color("arm_color")
    hl = P.u("hinge_length", 0.015, 0.025)
    parts = [Part("base", rounded_box((0, 0, Hb / 2), (L / 2, W / 2, Hb / 2), 0.004), None, BLACK),
             Part("hinge", box((-L / 2 + hl / 2 + 0.002, 0, Hb + g / 2), (hl / 2, 0.4 * W, g / 2 + 0.003)), None, BLACK),
             Part("arm", rounded_box((-L / 2 + La / 2, 0, Hb + g + Ha / 2), (La / 2, 0.45 * W, Ha / 2), 0.005), None, c)]
    pl = P.u("pad_length", 0.03, 0.05)
    x_front = -L / 2 + La
    parts.append(Part("press_pad", rounded_box((x_front - pl / 2 - 0.01, 0, Hb + g + Ha + 0.001), (pl / 2, 0.38 * W, 0.0028), 0.002),
                      "functional_press", P.color("pad_color", [BLACK, (0.6, 0.6, 0.62), (0.8, 0.1, 0.1)])))
    parts.append(Part("outlet", box((x_front - 0.008, 0, Hb + g - 0.0015), (0.005, 0.2 * W, 0.0025)), "avoid_outlet", METAL))
    return parts


def spray_bottle(P: Params) -> list[Part]:
    r, h, sq = P.u("bottle_radius", 0.028, 0.045), P.u("bottle_height", 0.11, 0.19), P.u("bottle_squash", 0.6, 1.0)
    sh, rn, nh = P.u("shoulder_height", 0.015, 0.03), P.u("neck_radius", 0.012, 0.016), P.u("neck_height", 0.025, 0.04)
    c = P.color("bottle_color")
    parts = [Part("bottle", frustum((0, 0, 0), (0, 0, h), 0.95 * r, r, squash=sq), None, c),
             Part("shoulder", frustum((0, 0, h - 0.001), (0, 0, h + sh), r, rn, squash=sq), None, c),
             Part("neck", frustum((0, 0, h + sh - 0.001), (0, 0, h + sh + nh), rn, rn), None, (0.9, 0.9, 0.9))]
    hc = P.color("head_color")
    tx, tw = P.u("trigger_depth", 0.007, 0.011), P.u("trigger_width", 0.014, 0.022)
    hl = 2 * rn + tx + 0.006 + P.u("head_extra_length", 0.03, 0.05)
    hw, hh = P.u("head_width", 0.024, 0.034), P.u("head_height", 0.028, 0.042)
    ztop, back = h + sh + nh - 0.002, -rn - 0.006
    front = back + hl
    parts.append(Part("head", rounded_box(((back + front) / 2, 0, ztop + hh / 2), (hl / 2, hw / 2, hh / 2), 0.006), None, hc))
    nz, nl, nr = ztop + 0.6 * hh, P.u("nozzle_length", 0.008, 0.015), P.u("nozzle_radius", 0.004, 0.007)
    parts.append(Part("nozzle", frustum((front - 0.002, 0, nz), (front + nl, 0, nz), nr, 0.85 * nr, segments=24), "avoid_nozzle", BLACK))
    tl = P.u("trigger_length_fraction", 0.6, 0.9) * (sh + nh - 0.004)
    tilt = P.u("trigger_tilt", 0.05, 0.25)
    R = rot([0, 1, 0], -tilt)
    top = np.array([front - tx / 2 - 0.004, 0, ztop + 0.004])
    parts.append(Part("trigger", rounded_box(top + R @ np.array([0, 0, -tl / 2]), (tx / 2, tw / 2, tl / 2), 0.003, R), "functional_trigger", hc))
    return parts


def hammer(P: Params) -> list[Part]:
    hl, hw, hd = P.u("handle_length", 0.22, 0.34), P.u("handle_width", 0.024, 0.034), P.u("handle_depth", 0.018, 0.028)
    parts = [Part("handle", rounded_box((0, 0, hl / 2), (hd / 2, hw / 2, hl / 2), 0.4 * min(hd, hw)), None, P.color("handle_color", [(0.75, 0.55, 0.3), (0.6, 0.4, 0.2), BLACK, (0.9, 0.7, 0.1)]))]
    gl, gt = P.u("grip_fraction", 0.35, 0.5) * hl, P.u("grip_thickness", 0.002, 0.004)
    parts.append(Part("grip", rounded_box((0, 0, gl / 2 + 0.01), (hd / 2 + gt, hw / 2 + gt, gl / 2), 0.4 * min(hd, hw) + gt), "functional_grip", P.color("grip_color")))
    hs, hL = P.u("head_section", 0.022, 0.032), P.u("head_length", 0.09, 0.14)
    hx, zc = P.u("head_offset", 0.1, 0.25) * hL, hl + hs / 2 - 0.01
    parts.append(Part("head", rounded_box((hx, 0, zc), (hL / 2, hs / 2, hs / 2), 0.003), None, METAL))
    fl = P.u("face_length", 0.008, 0.018)
    x_face = hx + hL / 2
    parts.append(Part("face", frustum((x_face - 0.002, 0, zc), (x_face + fl, 0, zc), 0.6 * hs, 0.55 * hs), "avoid_face", METAL))
    cl = P.u("claw_length", 0.03, 0.05)
    xb = hx - hL / 2
    claw = np.concatenate([box((xb + 0.002, 0, zc), (0.002, hs / 2 - 0.001, hs / 2 - 0.001)),
                           np.array([[xb - cl, 0.4 * hs, zc - 0.5 * cl], [xb - cl, -0.4 * hs, zc - 0.5 * cl],
                                     [xb - cl, 0.4 * hs, zc - 0.5 * cl - 0.004], [xb - cl, -0.4 * hs, zc - 0.5 * cl - 0.004]])])
    parts.append(Part("claw", claw, None, METAL))
    return parts


def syringe(P: Params) -> list[Part]:
    r, bl = P.u("barrel_radius", 0.005, 0.013), P.u("barrel_length", 0.05, 0.11)
    parts = [Part("barrel", frustum((0, 0, 0), (0, 0, bl), r, r), None, (0.9, 0.92, 0.95))]
    fl, ft = 2 * r + 2 * P.u("flange_overhang", 0.012, 0.025), P.u("flange_thickness", 0.0025, 0.004)
    parts.append(Part("flange", rounded_box((0, 0, bl - ft / 2), (fl / 2, 0.9 * r, ft / 2), 0.001), None, (0.9, 0.92, 0.95)))
    rl = P.u("rod_length", 0.02, 0.06)
    pc = P.color("plunger_color")
    parts.append(Part("rod", frustum((0, 0, bl - 0.002), (0, 0, bl + rl), 0.45 * r, 0.45 * r, segments=16), None, pc))
    pt, pr = P.u("pad_thickness", 0.0025, 0.004), P.u("pad_radius_ratio", 1.1, 1.6) * r
    parts.append(Part("thumb_pad", frustum((0, 0, bl + rl - 0.0005), (0, 0, bl + rl + pt), pr, pr), "functional_plunger", pc))
    hub = P.u("hub_length", 0.006, 0.012)
    parts.append(Part("hub", frustum((0, 0, 0.001), (0, 0, -hub), 0.45 * r, 0.25 * r), None, (0.3, 0.6, 0.9)))
    nl, nr = P.u("needle_length", 0.015, 0.035), P.u("needle_radius", 0.0004, 0.0007)
    parts.append(Part("needle", frustum((0, 0, -hub + 0.001), (0, 0, -hub - nl), nr, 0.6 * nr, segments=12), "avoid_needle", METAL))
    return parts


def hair_dryer(P: Params) -> list[Part]:
    r, bl = P.u("barrel_radius", 0.03, 0.045), P.u("barrel_length", 0.13, 0.21)
    c = P.color("body_color")
    nl = P.u("nozzle_length", 0.03, 0.05)
    parts = [Part("barrel", frustum((-bl / 2, 0, 0), (bl / 2, 0, 0), P.u("rear_radius_ratio", 0.9, 1.05) * r, r), None, c),
             Part("rear_cap", ellipsoid((-bl / 2, 0, 0), (P.u("cap_depth_ratio", 0.3, 0.6) * r, 0.9 * r, 0.9 * r)), None, c),
             Part("nozzle", frustum((bl / 2 - 0.002, 0, 0), (bl / 2 + nl, 0, 0), 0.85 * r, P.u("nozzle_ratio", 0.5, 0.75) * r,
                                    squash=P.u("nozzle_squash", 0.35, 1.0)), "avoid_nozzle", BLACK)]
    hl, hd, hw = P.u("handle_length", 0.09, 0.13), P.u("handle_depth", 0.028, 0.036), P.u("handle_width", 0.026, 0.034)
    tilt, hx = P.u("handle_tilt", 0.05, 0.35), P.u("handle_position", -0.3, 0.05) * bl
    top = np.array([hx, 0, -0.5 * r])
    R, d, handle = _handle_parts(P, top, hl, hd, hw, tilt, c, grip_round=0.01)
    parts.append(handle)
    sx, sw, shh = P.u("switch_depth", 0.004, 0.007), P.u("switch_width", 0.01, 0.015), P.u("switch_height", 0.014, 0.022)
    s = 0.5 * r + 0.006 + shh / 2 + P.u("switch_drop", 0.005, 0.02)
    parts.append(Part("switch", rounded_box(top + d * s + R @ np.array([hd / 2 + sx / 2 - 0.002, 0, 0]), (sx / 2, sw / 2, shh / 2), 0.0015, R),
                      "functional_switch", P.color("switch_color", [BLACK, (0.9, 0.9, 0.9), (0.1, 0.4, 0.8)])))
    return parts


def aerosol_can(P: Params) -> list[Part]:
    r, h = P.u("can_radius", 0.022, 0.034), P.u("can_height", 0.09, 0.19)
    c = P.color("can_color")
    sh, st = P.u("shoulder_height", 0.012, 0.025), P.u("shoulder_top_ratio", 0.45, 0.6) * r
    parts = [Part("base", frustum((0, 0, 0), (0, 0, 0.006), 0.93 * r, r), None, METAL),
             Part("can", frustum((0, 0, 0.005), (0, 0, h), r, r), None, c),
             Part("shoulder", frustum((0, 0, h - 0.001), (0, 0, h + sh), r, st), None, c)]
    vr = min(0.0125, 0.9 * st)
    parts.append(Part("valve_cup", frustum((0, 0, h + sh - 0.001), (0, 0, h + sh + 0.005), vr, vr), None, METAL))
    ar, ah = P.u("actuator_radius", 0.009, 0.013), P.u("actuator_height", 0.012, 0.02)
    z0 = h + sh + 0.004
    parts.append(Part("actuator", frustum((0, 0, z0), (0, 0, z0 + ah), ar, 0.95 * ar), "functional_actuator", P.color("actuator_color")))
    nr, nl = P.u("nozzle_radius", 0.0015, 0.0025), P.u("nozzle_length", 0.002, 0.005)
    nz = z0 + 0.65 * ah
    parts.append(Part("nozzle", frustum((ar - 0.002, 0, nz), (ar + nl, 0, nz), nr, nr, segments=16), "avoid_nozzle", BLACK))
    return parts


def glue_gun(P: Params) -> list[Part]:
    L, H, W = P.u("body_length", 0.12, 0.18), P.u("body_height", 0.042, 0.058), P.u("body_width", 0.03, 0.042)
    c = P.color("body_color")
    parts = [Part("body", rounded_box((0, 0, 0), (L / 2, W / 2, H / 2), P.u("body_rounding", 0.008, 0.015)), None, c)]
    nl, n0, zn = P.u("nozzle_length", 0.02, 0.035), P.u("nozzle_radius", 0.007, 0.01), P.u("nozzle_height", -0.1, 0.15) * H
    parts.append(Part("nozzle", frustum((L / 2 - 0.004, 0, zn), (L / 2 + nl, 0, zn), n0, 0.0025), "avoid_nozzle", METAL))
    parts.append(Part("nozzle_tip", frustum((L / 2 + nl - 0.001, 0, zn), (L / 2 + nl + 0.006, 0, zn), 0.0025, 0.001, segments=16), "avoid_nozzle", METAL))
    gl, zg = P.u("glue_stick_length", 0.02, 0.07), P.u("glue_stick_height", -0.1, 0.2) * H
    parts.append(Part("glue_stick", frustum((-L / 2 - gl, 0, zg), (-L / 2 + 0.005, 0, zg), 0.0056, 0.0056, segments=24), None, (0.95, 0.95, 0.85)))
    hl, hd, hw = P.u("handle_length", 0.08, 0.11), P.u("handle_depth", 0.028, 0.036), P.u("handle_width", 0.024, 0.032)
    tilt = P.u("handle_tilt", 0.15, 0.4)
    hx = -L / 2 + hd / 2 + 0.01 + P.u("handle_position", 0.0, 0.35) * (L - hd - 0.04)
    top = np.array([hx, 0, -H / 2 + 0.01])
    R, d, handle = _handle_parts(P, top, hl, hd, hw, tilt, c)
    parts.append(handle)
    tx, tw, th = P.u("trigger_depth", 0.012, 0.02), P.u("trigger_width", 0.01, 0.015), P.u("trigger_height", 0.028, 0.04)
    tc = top + d * (0.014 + th / 2) + R @ np.array([hd / 2 + tx / 2 - 0.003, 0, 0])
    parts.append(Part("trigger", rounded_box(tc, (tx / 2, tw / 2, th / 2), 0.003, R), "functional_trigger", P.color("trigger_color", [BLACK, (0.9, 0.6, 0.1), (0.2, 0.2, 0.8)])))
    return parts


CATEGORIES: dict[str, Category] = {
    c.name: c
    for c in [
        Category("drill", drill, ("index",), 1300.0, (0.15, 0.45), "cordless drill: body, chuck and bit, tilted handle, battery, trigger"),
        Category("pipette", pipette, ("thumb",), 700.0, (0.1, 0.35), "pipette: body with finger hook, plunger button on top, conical tip"),
        Category("stapler", stapler, ("index", "middle"), 1400.0, (0.1, 0.3), "desk stapler: base, hinged arm with press pad, staple outlet"),
        Category("spray_bottle", spray_bottle, ("index", "middle"), 500.0, (0.15, 0.35), "trigger spray bottle: oval bottle, neck, head with nozzle and trigger"),
        Category("hammer", hammer, ("thumb", "index", "middle"), 2500.0, (0.2, 0.45), "claw hammer: handle with grip, head with striking face and claw"),
        Category("syringe", syringe, ("thumb",), 1000.0, (0.08, 0.25), "syringe: barrel with flange, plunger with thumb pad, needle"),
        Category("hair_dryer", hair_dryer, ("index",), 600.0, (0.15, 0.35), "hair dryer: barrel, rear cap, nozzle, tilted handle with switch"),
        Category("aerosol_can", aerosol_can, ("index",), 700.0, (0.09, 0.3), "aerosol can: can, shoulder, valve cup, actuator with nozzle"),
        Category("glue_gun", glue_gun, ("index", "middle"), 700.0, (0.12, 0.35), "hot glue gun: body, metal nozzle, glue stick, tilted handle, long trigger"),
    ]
}
ALIASES = {"spray bottle": "spray_bottle", "spraybottle": "spray_bottle", "hair dryer": "hair_dryer", "hairdryer": "hair_dryer",
           "aerosol can": "aerosol_can", "aerosol": "aerosol_can", "glue gun": "glue_gun", "gluegun": "glue_gun"}


def parameter_ranges(category: str) -> dict[str, tuple]:
    """Every parameter a category draws and its range (from one recorded draw)."""
    P = Params(np.random.default_rng(0))
    CATEGORIES[category].generate(P)
    return P.ranges
