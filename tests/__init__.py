# A regular package: pymycobot 4.0.7 installs a top-level `tests` package into site-packages, which
# would otherwise shadow this folder for `from tests.test_cache_batch import ...`.
