"""The palpation bench: the myArm m750 and its gripper, the RealSense camera, calibration, cube
tracking and the probe routine, each with a simulated twin (``hardware.interfaces``)."""
