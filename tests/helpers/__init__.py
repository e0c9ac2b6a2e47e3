"""Helpers shared by the test modules (import them as `from helpers.NAME import ...`; tests/ is on sys.path).

Fixtures live in tests/conftest.py; plain functions and classes that several test files need live here, so
that no test file imports from another.
"""
