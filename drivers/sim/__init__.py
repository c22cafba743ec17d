"""Simulated twins of the bench devices, all fed by one simulated light path.

``light_path`` holds the optics and detector physics and the simulated clock, shared by the
twins of one bench through ``DriverContext.shared``; ``slm`` and ``cameras`` are thin twins
of the real drivers (same bases, only the device I/O differs); ``faults`` injects timeouts,
dropped and stuck frames, write errors and disconnects by count.
"""
