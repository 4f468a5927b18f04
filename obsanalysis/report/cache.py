"""The report's on-disk cache (figure SVGs, typeset equations, derivations): the package's
:class:`~obsanalysis.diskcache.DiskCache` under ``<study>/report-cache``."""

from ..diskcache import DIRNAME, DiskCache, digest, file_stamp, source_hash

__all__ = ["DIRNAME", "DiskCache", "digest", "file_stamp", "source_hash"]
