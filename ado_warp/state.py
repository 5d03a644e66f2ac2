"""The one state and control layout that every dynamics model writes and every critic reads.

A state row has ``NX`` float32 entries, in this order:

====  =========  ======================================================
idx   name       meaning
====  =========  ======================================================
0     X          world x of the body origin [m]
1     Y          world y of the body origin [m]
2     Z          world z of the body origin [m]
3     ROLL       roll phi [rad], ZYX Euler (yaw, then pitch, then roll)
4     PITCH      pitch theta [rad], positive = nose down (right-hand about body y)
5     YAW        yaw psi [rad], counter-clockwise from world +x
6     VX         body-frame forward velocity [m/s]
7     VY         body-frame lateral (left) velocity [m/s]
8     WZ         body-frame yaw rate [rad/s]
====  =========  ======================================================

A control row has ``NU`` entries: ``SPEED`` (commanded forward speed [m/s]) and ``STEER``
(front-wheel steering angle [rad], positive turns left, i.e. counter-clockwise).

Rollout outputs have shape ``(K, H, NX)``: row ``[k, t]`` is the state *after* applying control
``t`` of sample ``k`` for one model step ``dt``. The same indices are mirrored as ``wp.constant``
values in :mod:`ado_warp.kernels.layout`.
"""

X, Y, Z, ROLL, PITCH, YAW, VX, VY, WZ = range(9)
NX = 9
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "wz")

SPEED, STEER = range(2)
NU = 2
CONTROL_NAMES = ("speed", "steer")
