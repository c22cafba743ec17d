"""Fakes that speak the real device interfaces (vendor C symbols, vendor Python wrappers), for tests."""
