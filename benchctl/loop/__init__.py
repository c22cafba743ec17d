"""The real-time loop: stages, controller, executor."""
