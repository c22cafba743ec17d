"""MCAP session recording and replay: one ``.mcap`` file per closed-loop run.

``schemas`` holds the topic names and message schemas, ``writer`` the non-blocking
recorder the loop feeds, ``reader`` the typed reader (also for files cut short) and
``summary`` the replay summary recomputed from the recorded data.
"""
