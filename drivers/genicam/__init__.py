"""GenICam cameras through their vendor's GenTL producer and Harvesters (``pip install
'benchctl[genicam]'``): Basler, FLIR, Allied Vision and other GenTL producers. ``camera`` is the
driver (entry point ``genicam-camera``); Harvesters is imported when a camera opens.
"""
