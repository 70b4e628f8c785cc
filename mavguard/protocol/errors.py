"""The two error types of the protocol layer, in the h11 style.

Whose fault is it?  That decides what the caller does next:

- ``RemoteProtocolError``: the peer sent something we cannot use (a frame whose
  CRC or signature does not verify, a payload of the wrong message).  The proxy
  forwards the original bytes unchanged and reports it; it never drops a link
  over it.
- ``LocalProtocolError``: our own caller asked for something impossible (re-sign
  a signed frame without the key, set a NaN position, build a MAVLink 1 frame for
  a message id above 255).  That is a bug or a configuration error on our side.

Splitting a datagram never raises either: garbage is classified, not rejected
(``frames.split``).
"""

from __future__ import annotations

__all__ = ["ProtocolError", "RemoteProtocolError", "LocalProtocolError", "SigningKeyRequired"]


class ProtocolError(Exception):
    """Base class of the protocol layer's errors."""


class RemoteProtocolError(ProtocolError):
    """The peer sent something malformed or unverifiable."""


class LocalProtocolError(ProtocolError):
    """The caller misused the API (programming or configuration error)."""


class SigningKeyRequired(LocalProtocolError):
    """A signed frame was to be rewritten but no signing key was given.

    Rewriting a signed frame without re-signing it would make the receiver drop
    it (MAVLink 2 signing), so the rewrite is refused; the caller forwards the
    original frame unchanged and alerts.
    """
