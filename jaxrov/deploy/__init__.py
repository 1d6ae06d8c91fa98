"""The companion-computer side of the paper's harbour trial, NumPy only.

``python -m jaxrov.deploy.run`` flies a frozen policy (``policy.npz``) on a BlueROV2 running
ArduSub over MAVLink: telemetry in, the training observation rebuilt with the same rules
(:func:`jaxrov.task.observe`) from the vehicle's position and the mission's *virtual*
obstacles, a heading change out as a GUIDED velocity + yaw setpoint. Around it: safety
watchdogs (:mod:`~jaxrov.deploy.safety`), MAVLink 2 signing, a JSONL mission log with a
shadow simulation (the digital twin, :mod:`~jaxrov.deploy.report`) and a simulated ArduSub
vehicle (:mod:`~jaxrov.deploy.sim`) so all of it runs and is tested without a vehicle.

Modules: :mod:`~jaxrov.deploy.mission` (mission file, validation, policy compatibility),
:mod:`~jaxrov.deploy.estimate` (the state estimate: :mod:`jaxrov.estimator` on the vehicle),
:mod:`~jaxrov.deploy.safety` (pure failsafe state machine and exit codes),
:mod:`~jaxrov.deploy.link` (MAVLink connection, ArduSub protocol),
:mod:`~jaxrov.deploy.loop` (decisions, setpoints, shadow run),
:mod:`~jaxrov.deploy.log` (the JSONL mission log and its live subscribers),
:mod:`~jaxrov.deploy.run` (CLI), :mod:`~jaxrov.deploy.sim` (simulated vehicle, fault
injection, link fuzzer), :mod:`~jaxrov.deploy.report` (digital-twin figure and statistics),
:mod:`~jaxrov.deploy.twin` (the live digital twin's web page, ``--twin``, and replay; its web
stack is the optional ``twin`` extra, imported only when a server starts).
A small behaviour-cloned demonstration policy is fitted outside this package, by
:mod:`jaxrov.imitation`.

Nothing in this package imports JAX, directly or indirectly (``tests/test_deploy_loop.py``
checks it in a fresh interpreter), so it runs on a BlueOS companion computer with NumPy and
pymavlink alone.
"""
