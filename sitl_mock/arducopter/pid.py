"""libraries/AC_PID: ``AC_PID`` (PSC_ACCZ, ATC_RAT_*), ``AC_PID_Basic`` (PSC_VELZ) and
``AC_PID_2D`` (PSC_VELXY), the loops' PIDs with their filters and integrator limits
(docs/mock_arducopter.md, sections 3 and 4).

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

from .control import _alpha, _constrain, _limit_length


# ---------------------------------------------------------------------------------------------
# AC_PID family
# ---------------------------------------------------------------------------------------------
class _PID:
    """AC_PID (libraries/AC_PID/AC_PID.cpp ``update_all``, ``update_i``): filtered target
    (FLTT), error (FLTE) and derivative (FLTD); the integrator only unwinds while limited."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_t = self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.target = self.error = self.derivative = 0.0
        self.integrator = 0.0

    def update_all(self, target, measurement, dt, limit):
        if self.reset_filter:
            self.reset_filter = False
            self.target = target
            self.error = target - measurement
            self.derivative = 0.0
        else:
            last = self.error
            self.target += _alpha(dt, self.flt_t) * (target - self.target)
            self.error += _alpha(dt, self.flt_e) * ((self.target - measurement) - self.error)
            if dt > 0.0:
                self.derivative += _alpha(dt, self.flt_d) * ((self.error - last) / dt - self.derivative)
        if self.ki != 0.0 and dt > 0.0:
            if not limit or (self.integrator > 0.0 > self.error) or (self.integrator < 0.0 < self.error):
                self.integrator = _constrain(self.integrator + self.error * self.ki * dt, -self.imax, self.imax)
        else:
            self.integrator = 0.0
        return self.error * self.kp + self.integrator + self.derivative * self.kd

    def get_ff(self):
        return self.target * self.ff


class _PIDBasic:
    """AC_PID_Basic (``update_all``, ``update_i``): PSC_VELZ."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.target = self.error = self.derivative = self.integrator = 0.0

    def update_all(self, target, measurement, dt, limit_neg, limit_pos):
        if self.reset_filter:
            self.reset_filter = False
            self.target = target
            self.error = target - measurement
            self.derivative = 0.0
        else:
            last = self.error
            self.target = target
            self.error += _alpha(dt, self.flt_e) * ((target - measurement) - self.error)
            if dt > 0.0:
                self.derivative += _alpha(dt, self.flt_d) * ((self.error - last) / dt - self.derivative)
        if self.ki != 0.0:
            if not ((limit_neg and self.error < 0.0) or (limit_pos and self.error > 0.0)):
                self.integrator = _constrain(self.integrator + self.error * self.ki * dt, -self.imax, self.imax)
        else:
            self.integrator = 0.0
        return self.error * self.kp + self.integrator + self.derivative * self.kd + self.target * self.ff


class _PID2D:
    """AC_PID_2D (``update_all``, ``update_i``): PSC_VELXY, error and derivative filters;
    the integrator does not grow along the direction the output is limited in."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.error = [0.0, 0.0]
        self.derivative = [0.0, 0.0]
        self.integrator = [0.0, 0.0]
        self.target = [0.0, 0.0]

    def update_all(self, tx, ty, mx, my, dt, limit):
        if self.reset_filter:
            self.reset_filter = False
            self.error = [tx - mx, ty - my]
            self.derivative = [0.0, 0.0]
        else:
            lx, ly = self.error
            ae, ad = _alpha(dt, self.flt_e), _alpha(dt, self.flt_d)
            self.error = [lx + ae * ((tx - mx) - lx), ly + ae * ((ty - my) - ly)]
            if dt > 0.0:
                self.derivative = [self.derivative[0] + ad * ((self.error[0] - lx) / dt - self.derivative[0]),
                                   self.derivative[1] + ad * ((self.error[1] - ly) / dt - self.derivative[1])]
        self.target = [tx, ty]
        dix, diy = self.error[0] * self.ki * dt, self.error[1] * self.ki * dt
        if (limit[0] or limit[1]) and (dix * limit[0] + diy * limit[1]) > 0.0:
            dix = diy = 0.0
        ix, iy, _ = _limit_length(self.integrator[0] + dix, self.integrator[1] + diy, self.imax)
        self.integrator = [ix, iy]
        return (self.error[0] * self.kp + ix + self.derivative[0] * self.kd + tx * self.ff,
                self.error[1] * self.kp + iy + self.derivative[1] * self.kd + ty * self.ff)
