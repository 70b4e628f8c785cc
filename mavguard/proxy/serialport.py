"""The ``serial`` end: a serial port through pyserial, reopened with backoff if it goes away."""

from __future__ import annotations

import errno

from .streamlink import ReconnectingStream
from .transport import Endpoint, LinkError

__all__ = ["SerialLink"]


class SerialLink(ReconnectingStream):
    """A serial port (pyserial), raw, 8N1, no flow control; reopened if it goes away."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        try:
            import serial  # pyserial
        except ImportError:
            self._ep.close()
            raise LinkError(f"cannot open {self.url}: pyserial is not installed (pip install pyserial)") from None
        self._serial = serial
        try:
            first = self._open()
        except OSError as exc:
            self._ep.close()
            raise LinkError(f"cannot open {self.url}: {exc.strerror or exc}") from None
        self._lost_ev.clear()
        self._add(*first)
        self._start()

    @property
    def url(self) -> str:
        return f"serial:{self.endpoint.host}:{self.endpoint.port}"

    @property
    def peers(self) -> list:
        return [(self.endpoint.host, self.endpoint.port)]

    def _open(self):
        serial = self._serial
        try:
            port = serial.Serial(self.endpoint.host, self.endpoint.port, timeout=0, write_timeout=0,
                                 exclusive=True)
        except serial.SerialException as exc:
            raise OSError(getattr(exc, "errno", None) or errno.EIO,
                          str(exc.args[1] if len(exc.args) > 1 else exc)) from None
        except ValueError as exc:  # pyserial: a baud rate the port does not take
            raise OSError(errno.EINVAL, str(exc)) from None
        return port.fileno(), port, (self.endpoint.host, self.endpoint.port)
