"""The fault harness of the tests and the fuzz bench: faults on the link between the guard
and its peers, through the real stack on loopback.

- ``fuzz``: the fuzz datagrams (``fuzz_datagrams``) and their paced sender, the
  loopback sockets' receive queues (``udp_queues``)
- ``relay``: the in-path UDP fault relay, a process (loss, duplication, reordering,
  silence, fuzz from the trusted peer's address), and its handle (``start_relay``)
- ``gcs``: a scripted GCS whose clock runs on through a vehicle reboot (``FaultGcs``)
- ``recordings``: the guard's MCAP and tlog read back and checked (``check_recordings``)
- ``stack``: GCS -> [relay] -> guard -> relay -> vehicle (``start_fault_stack``)

``mavguard.testing_faults`` flies the fuzz through it (``fuzz_flight``, ``check_fuzz``)
and re-exports the names above.
"""
