"""Fixtures that build tiny real inputs for the tests, loaded by ``tests/conftest.py``.

- ``builders.stores``: the toy store ready for ``materialise_windows`` (``make_toy_store`` and
  its parts ``write_base``, ``write_features``, ``write_windows``, ``write_text``) and
  ``expected_obs``, the windows' observations computed the slow way.
- ``builders.runs``: the toy store materialised (``build_store``, ``make_windows_store``) and
  ``tiny``-preset runs trained on it (``train_tiny``, ``make_tiny_runs``).
- ``builders.features``: S3D-format feature files and the base tables of the feature-import
  tests (``write_s3d``, ``frames_for``, ``write_tables``, ``write_files``, ``write_malicious``,
  ``runs_code``).
- ``builders.toy``: the constants the toy stores are built from (``DATASET``, ``DIM``, ...), the
  only thing a test imports from here.

Every builder is a session-scoped factory fixture (it returns the function), so module-scoped
fixtures of the test files can request it too.
"""
