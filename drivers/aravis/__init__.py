"""GigE Vision cameras through Aravis (GObject introspection: the ``gir1.2-aravis-0.8`` typelib
and PyGObject, ``pip install 'benchctl[aravis]'``). ``camera`` is the driver (entry point
``aravis-camera``); Aravis is imported when a camera opens.
"""
