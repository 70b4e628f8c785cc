"""Tables 6 and 7 of the paper: five attack settings, the paper's printed numbers, and
the scenarios that reproduce them (bias attack, resp. hybrid attack, from 5 s, no
AUD, p_d(t) = [0.75 sin(pi t / 5), 0.75 cos(pi t / 5), 1], 30 s)."""

from __future__ import annotations

import copy

from sitl_mock.scenario import Scenario, scenario_from_dict

VARPI = [[0.9, 0.8, 0.0], [0.7, 0.6, 0.0], [0.4, 0.5, 0.0], [0.5, 0.5, 0.0], [0.1, 0.4, 0.0]]
DELTA = [[5.0] * 3, [4.0] * 3, [3.0] * 3, [2.0] * 3, [2.0] * 3]
OMEGA = [3.0, 0.5, 2.0, 1.5, 1.0]
V_PRINTED = [[[0.8, 0.9, 0.0], [0.0, 0.0, 0.0]], [[0.5, 0.6, 0.0], [0.0, 0.0, 0.0]],
             [[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], [[4.0, 2.0, 0.0], [0.0, 0.0, 0.0]],
             [[5.0, 4.0, 0.0], [0.0, 0.0, 0.0]]]

# The paper's printed values: {table: {method: {metric: [5 columns]}}}
PAPER = {
    6: {"proposed": {"mae_p": [0.0013, 0.0012, 0.0012, 0.0012, 0.0012],
                     "std_p": [0.0025] * 5,
                     "mae_att": [0.0011, 0.0009, 0.0008, 0.0006, 0.0006],
                     "std_att": [0.0056, 0.0050, 0.0045, 0.0042, 0.0041]},
        "ref16": {"mae_p": [2.0573, 0.8946, 0.3040, 0.0220, 0.0191],
                  "std_p": [0.8292, 0.3557, 0.1007, 0.0058, 0.0061],
                  "mae_att": [0.0164, 0.0143, 0.0340, 0.0092, 0.0086],
                  "std_att": [0.9566, 0.5181, 0.0499, 0.0240, 0.0238]}},
    7: {"proposed": {"mae_p": [0.0013, 0.0012, 0.0012, 0.0012, 0.0012],
                     "std_p": [0.0025] * 5,
                     "mae_att": [0.0013, 0.0008, 0.0009, 0.0007, 0.0006],
                     "std_att": [0.0052, 0.0046, 0.0044, 0.0040, 0.0039]},
        "ref16": {"mae_p": [2.0562, 0.9033, 0.2791, 0.0740, 0.0678],
                  "std_p": [0.8488, 0.3706, 0.1798, 0.0727, 0.0859],
                  "mae_att": [0.0557, 0.0160, 0.0462, 0.0513, 0.0417],
                  "std_att": [0.9142, 0.5263, 0.2718, 0.1081, 0.0963]}},
}

BASE = {
    "frame": "enu", "duration": 30.0, "plant": "rigid-body",
    "trajectory": {"kind": "circle", "radius": 0.75, "omega": 0.6283185307179586,
                   "center": [0.0, 0.0, 1.0], "fields": "pva", "rate": 50.0},
}


def column_scenario(table: int, col: int, plant: str) -> Scenario:
    """The scenario of column ``col`` (0..4) of Table ``table`` (6: bias, 7: hybrid)."""
    if table not in (6, 7) or not 0 <= col < 5:
        raise ValueError("tables 6 and 7 have columns 1..5")
    doc = copy.deepcopy(BASE)
    doc["plant"] = plant
    doc["name"] = f"table{table}-col{col + 1}"
    att = {"onset": 5.0, "varpi": VARPI[col], "delta_inf": DELTA[col]}
    if table == 6:
        att["kind"] = "bias"
    else:
        w = OMEGA[col]
        att.update(kind="hybrid", W=[[0.0, w], [-w, 0.0]], V=V_PRINTED[col], phi0=[0.0, 1.0])
    doc["attack"] = att
    return scenario_from_dict(doc, f"table {table} column {col + 1}")


def column_label(table: int, col: int) -> str:
    v = VARPI[col]
    s = f"varpi=diag({v[0]:g},{v[1]:g},{v[2]:g}) d_inf={DELTA[col][0]:g}"
    if table == 7:
        s += f" w={OMEGA[col]:g}"
    return s
