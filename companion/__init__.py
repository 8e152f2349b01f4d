"""companion: GNSS-free landing navigation for a UAV companion computer.

A strapdown INS (SINS) mechanised in the local-level NED frame is corrected by
photogrammetric fixes (camera pose from three ground landmarks R, G, B) through a
loosely coupled, closed-loop 15-state error-state Kalman filter, after
Groves, *Principles of GNSS, Inertial, and Multisensor Integrated Navigation
Systems*, 2nd ed. (ch. 2, 5, 14), and the research paper in docs/.

Conventions (declared once here, used everywhere)
-------------------------------------------------
Frames
    i ECI, e ECEF (WGS-84), n local-level NED at the vehicle, b body = IMU axes
    forward-right-down (FRD), c camera (x right, y down, z forward), w landmark
    map = NED about the touchdown point.
Rotations
    ``C_ab`` is the DCM taking b-resolved vectors to a: ``v_a = C_ab @ v_b``.
    ``q_ab`` is the same rotation as a unit quaternion, scalar first ``[w, x, y, z]``.
    Euler angles are ZYX (yaw, then pitch, then roll): ``C_nb = Rz(yaw) Ry(pitch) Rx(roll)``;
    yaw is reported in [-180 deg, 180 deg).
Vectors
    Names end with the resolving frame: ``v_eb_n`` is the velocity of b with
    respect to e resolved in n; ``omega_ib_b``, ``f_ib_b`` are IMU angular rate and
    specific force.  Relative positions are ``r_<point><origin>_<frame>``.
Units
    SI and radians internally with no suffix; any other unit carries a suffix
    (``_deg``, ``_us``, ``_px``, ``_hz``).  Noise: ``*_sd`` is one sigma, ``*_var`` a
    variance, ``*_psd`` a root power spectral density.  Core time is float seconds.
Heights
    Every height is ellipsoidal (WGS-84) unless its name says otherwise.
Shapes
    Single vectors are ``(3,)``, stacks ``(n, 3)`` and ``(n, 3, 3)``; every function
    says which it takes.

The core (frames, earth, strapdown, eskf, vision, estimator, timesync, phases) is pure and
synchronous: no clocks, sockets, asyncio or logging configuration.
"""

__version__ = "0.1.0"
