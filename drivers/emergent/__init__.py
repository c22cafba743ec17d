"""Emergent Vision Technologies cameras (HR-500-S-M and others) through Emergent's EVT_Py.

EVT_Py is the eSDK's own cffi wrapper; it ships with the eSDK, not on PyPI, and loads
``$EMERGENT_DIR/eSDK/lib/libEmergentCameraC.so``. ``camera`` is the driver (entry point
``emergent-camera``).
"""
