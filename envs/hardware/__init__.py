"""The hardware path: a fold server on the robot PC and the fold env that talks to it.

* :mod:`envs.hardware.protocol` -- the wire protocol (ZeroMQ + msgpack, versioned, bounded).
* :mod:`envs.hardware.client` -- :class:`HardwareFoldEnv` (backend ``"hardware"``) and its client.
* :mod:`envs.hardware.server` -- the robot-side server (``python -m envs.hardware.server``).
* :mod:`envs.hardware.drivers` -- the ``sim`` (SAPIEN + cloth) and ``franky`` (Franka) drivers.
* :mod:`envs.hardware.cameras` -- sim, OpenCV and RealSense cameras.
* :mod:`envs.hardware.calibration` -- pixel <-> base frame (``python -m envs.hardware.calibrate``).
* :mod:`envs.hardware.safety` -- the workspace box every motion is checked against.

Set-up and use: ``docs/robot_setup.md``.
"""
