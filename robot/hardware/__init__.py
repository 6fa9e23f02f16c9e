"""Adapters for the real robot behind robot/'s interfaces: the Lite 6 arm (xArm SDK), the base RealSense D435i
(pyrealsense2), the tip camera (OpenCV video capture) and the wall clock.

Each vendor SDK is optional (``pip install 'detect2grasp[hardware]'``) and imported only when a device is opened.
These adapters have not yet run against the real devices: the tests drive them through doubles of the SDKs' calls
(tests/doubles.py) and the tip camera through real video files. Bring a robot up with ``detect2grasp hardware
check``, which only reads, before any command that moves it.
"""
