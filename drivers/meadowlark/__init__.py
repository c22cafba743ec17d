"""Meadowlark Optics SLMs through the Blink SDK's C wrapper (ctypes; nothing to pip-install).

``blink`` tells the SDK variant from its header and binds the C functions; ``slm`` is the
``SLMBase`` driver (entry point ``meadowlark-slm``).
"""
