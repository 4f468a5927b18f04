"""The package's version and the schema version of the files it writes: a leaf that
every module may import (nothing here imports the package)."""

__version__ = "0.9.2"
SCHEMA_VERSION = 2
