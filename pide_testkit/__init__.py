"""What the tests and the benchmarks share, so that no benchmark imports a test file.

Not part of the service (no node, command or library module imports it; the Docker image leaves it out);
its modules need the ``test`` extra (``pip install -e ".[test]"``: hypothesis for :mod:`pide_testkit.fuzz`).

- :mod:`pide_testkit.bus`: free loopback ports, ``pide`` node subprocesses, peer sessions, polling, compose files
  (the tests import it as ``svc_util``);
- :mod:`pide_testkit.stamped`: the wire encoders with the send times filled in (the tests' ``stamped``);
- :mod:`pide_testkit.probes`: the forged messages of the one-message-stop tests and the spoofing probe of a
  secure run (tests/test_robustness.py, test_faults.py, test_security_spoof.py; benchmarks/faults.py);
- :mod:`pide_testkit.fuzz`: the fuzzing properties (tests/test_fuzz.py; benchmarks/fuzz_long.py).
"""
