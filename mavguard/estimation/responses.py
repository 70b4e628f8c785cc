"""The chain's responses to a unit pulse, measured by running it: F_hat's response to an
error the model does not predict (h of 13.3, ``spurious_response``, and its taps,
``spurious_taps``) and the detector-filtered F_hat's response to one sample of telemetry
error (``noise_response``, section 7).  Each runs engines of the configuration (the class
is passed in, ``engine``: this module does not import engine.py, which calls it) through
the batch path, and is cached per configuration.  ``engine.spurious_response`` ... are the
public forms.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from .calllog import CallLog
from .model import Reference
from .validity import ModelError


_SPURIOUS: dict = {}

#: where the responses are kept across processes (``stored``); "" or "off": nowhere
CACHE_ENV = "MAVGUARD_CACHE"
KEEP = 256  # files kept (two per configuration)
_CODE: list = []  # the fingerprint of the code the responses come from, once per process


def _code() -> str:
    """What the responses depend on besides the configuration: the estimation modules'
    source, numpy's and Python's versions and the machine; a change of any of them is
    another key, so a stored response is never read by code it does not come from."""
    if not _CODE:
        import platform

        h = hashlib.sha256()
        for f in sorted(Path(__file__).parent.glob("*.py")):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
        h.update(f"{np.__version__} {sys.version} {platform.machine()}".encode())
        _CODE.append(h.hexdigest())
    return _CODE[0]


def _stable(x):
    """``x`` (the gains: dicts of arrays and of the design's notes) as a value whose repr is
    the same in every process: the in-process keys take np.asarray(v).tobytes() of every
    gain, which for a dict is the address of the object."""
    if isinstance(x, dict):
        return tuple(sorted((str(k), _stable(v)) for k, v in x.items()))
    if isinstance(x, (list, tuple)):
        return tuple(_stable(v) for v in x)
    if isinstance(x, np.ndarray) and x.dtype != object:
        return x.dtype.str, x.shape, x.tobytes()
    if x is None or isinstance(x, (bool, int, float, str, bytes)):
        return x
    return repr(x)


def _name(engine) -> str:
    return f"{engine.__module__}.{engine.__qualname__}"


def _cache_dir() -> Optional[Path]:
    where = os.environ.get(CACHE_ENV)
    if where is not None:
        return None if where in ("", "off") else Path(where)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mavguard" / "responses"


def stored(kind: str, key: tuple, compute) -> tuple:
    """``compute()`` (a tuple of float arrays) for ``key``, kept in a file of the user's
    cache (``$MAVGUARD_CACHE``, else ``$XDG_CACHE_HOME/mavguard/responses``, else
    ``~/.cache/...``; "off": not kept): the pulse experiments cost a command 50-100 ms at
    its first engine and are the same in every process for the same configuration and
    code (``_code``), so a second process reads the same arrays back, bit for bit.  A file
    that cannot be read or written is computed again, as without a cache."""
    d = _cache_dir()
    if d is None:
        return compute()
    name = hashlib.sha256(repr((kind, key, _code())).encode()).hexdigest()[:32]
    path = d / f"{kind}-{name}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            got = tuple(z[f"a{i}"] for i in range(len(z.files)))
        if got and all(a.dtype.kind == "f" and np.all(np.isfinite(a)) for a in got):
            return got  # (a damaged file, or one not of float arrays, is computed again)
    except (OSError, ValueError, KeyError, EOFError):
        pass
    out = compute()
    try:
        import tempfile

        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".npz.part")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **{f"a{i}": np.asarray(a) for i, a in enumerate(out)})
        os.replace(tmp, path)  # whole or not at all, whoever else writes it
        kept = sorted(d.glob("*.npz"), key=lambda f: f.stat().st_mtime)
        for f in kept[:-KEEP]:  # the oldest beyond KEEP: a cache, not an archive
            f.unlink(missing_ok=True)
    except OSError:
        pass
    return out


def spurious_response(engine, config, seconds: float = 4.0, channel: str = "accel") -> np.ndarray:
    """h of (13.3): F_hat's response to an error the model does not predict, sampled at
    the nominal rate: h[k, i, j] is F_hat_j k samples after a unit error on axis i at one
    sample.  The filter sees the error only at its samples: as ATTITUDE's tilt
    (a = g tan(tilt)) and, integrated, in position and velocity (``channel`` "accel",
    the error a first-order hold of its samples, a unit hat here), or as ATTITUDE's body
    rates (``channel`` "rate": an error of the acceleration's rate, at one sample).  Any
    error is a sum of such pulses, one per sample, so by linearity F_hat's spurious part
    is the convolution of the pulses' sizes with h (13.3).

    The chain is linear in its inputs, so the response does not depend on the command:
    the experiment flies open loop (an acceleration-only setpoint of zero, u = 0) from
    rest.
    """
    from dataclasses import replace
    dt = 1.0 / config.rate
    warm, n = int(round(1.0 / dt)), int(round(seconds / dt))
    amp = 1e-3  # small enough that tan(tilt) = tilt to 1e-7
    ref = Reference(acceleration=np.zeros(3))
    g = 9.80665
    out = np.zeros((n + 1, 3, 3))
    for i in range(3):
        eng = engine(replace(config, compensation="none", model_error=ModelError(), envelope=None,
                             estimate_noise=False))
        calls = []
        for k in range(warm + n + 1):
            q = k - warm  # the pulse's sample
            e = amp if q == 0 else 0.0
            pos, vel = np.zeros(3), np.zeros(3)
            att = [0.0] * 6
            if channel == "rate":
                # an error of the acceleration's rate: body rates (q = pitch', p = roll')
                if i == 0:
                    att[4] = -e / g
                elif i == 1:
                    att[3] = e / g
            else:
                # the hat from sample q - 1 to q + 1, integrated exactly
                if q > 0:
                    vel[i] = amp * dt
                    pos[i] = amp * dt * (q * dt)
                elif q == 0:
                    vel[i] = 0.5 * amp * dt
                    pos[i] = amp * dt * dt / 6.0
                if i == 0:
                    att[1] = -math.atan(e / g)
                elif i == 1:
                    att[0] = math.atan(e / g)
            calls.append((k * dt, pos, vel, ref, tuple(att)))
        # the experiment through the batch path (the same equations as step, section 12)
        F = eng.run_log(CallLog.from_calls(calls)).F_hat
        out[:, i] = F[warm:] / amp
    return out


_NOISE: dict = {}


def noise_response(engine, config, seconds: float = 4.0) -> tuple:
    """(S_p, S_v): per axis of F_hat, the sum over the three measured axes and over time
    of the squared response of the detector-filtered F_hat to a unit error of the
    measured position (S_p) or velocity (S_v) at one sample, sampled at the nominal rate
    (``Engine.noise_f``).  The experiment holds a hover setpoint (position, velocity and
    acceleration given, so that every loop of the command runs on the measured state, as
    the GCS's do) on a vehicle at rest, with the error in the telemetry only; the chain
    is linear there (no envelope, no model-error allowance, no compensation).  Cached
    per configuration."""
    m = config.model
    # by value (``_stable``): equal configurations loaded apart share it, in a process as on disk
    key = (config.rate, config.estimator, config.attack_omega, repr(config.lagaware), m.lag.wn, m.lag.zeta,
           m.structure, m.kp.tobytes(), m.kv.tobytes(), m.ki.tobytes(), m.kd.tobytes(), m.kd_lp,
           config.detector.tau, _stable(config.gains), seconds, _name(engine))
    hit = _NOISE.get(key)
    if hit is None:
        hit = _NOISE[key] = stored("noise", key, lambda: _noise_response(engine, config, seconds))
    return hit


def _noise_response(engine, config, seconds: float) -> tuple:
    from dataclasses import replace
    dt = 1.0 / config.rate
    warm, n = int(round(1.0 / dt)), int(round(seconds / dt))
    amp = 1e-3
    ref = Reference.trusted(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    tau = config.detector.tau
    k = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
    S = []
    for which in (0, 3):  # position, velocity
        tot = np.zeros(3)
        for i in range(3):
            eng = engine(replace(config, compensation="none", model_error=ModelError(), envelope=None,
                                 estimate_noise=False, sigma_p=0.0, sigma_v=0.0))
            calls = []
            for s in range(warm + n + 1):
                x = [0.0] * 6
                if s == warm:
                    x[which + i] = amp
                calls.append((s * dt, x[:3], x[3:], ref, (0.0,) * 6))
            # through the batch path (the same equations as step, section 12)
            h = eng.run_log(CallLog.from_calls(calls)).F_hat[warm:] / amp
            y = np.zeros(3)
            for row in h:  # the detector's low-pass (detector.ema), sample by sample
                y = y + k * (row - y)
                tot += y * y
        S.append(tot)
    return S[0], S[1]


def spurious_taps(engine, config, tail: float = 1e-3) -> np.ndarray:
    """|h| of ``spurious_response`` for the acceleration error (input axes 0-2) and its
    rate (input axes 3-5, the horizontal ones read from ATTITUDE), cut where what is left
    of each response is below ``tail`` of its sum (13.3); cached per configuration."""
    m = config.model
    key = (config.rate, config.estimator, config.attack_omega, repr(config.lagaware), m.lag.wn, m.lag.zeta,
           _stable(config.gains), tail, _name(engine))
    hit = _SPURIOUS.get(key)
    if hit is None:
        hit = _SPURIOUS[key] = stored("taps", key, lambda: (_taps(engine, config, tail),))[0]
    return hit


def _taps(engine, config, tail: float) -> np.ndarray:
    H = np.abs(np.concatenate([spurious_response(engine, config),
                               spurious_response(engine, config, channel="rate")], axis=1))
    total = H.sum(axis=0)
    left = total[None] - np.cumsum(H, axis=0)  # what is left after each tap
    ok = np.all(left <= tail * np.maximum(total, 1e-12)[None], axis=(1, 2))
    n = int(np.argmax(ok)) + 1 if ok.any() else H.shape[0]
    return np.ascontiguousarray(H[:n])
