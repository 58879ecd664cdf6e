"""aotpy's most pedantic read of an AOT file: every issue down to PEDANTIC level is reported.

    python bench/aot_verify.py FILE.fits
"""

import sys

import aotpy
from aotpy.io.fits._file import AOTFITSErrorLevel

from importlib.metadata import version

print(f"aotpy {version('aotpy')}: verify_file({sys.argv[1]!r}, log_level=PEDANTIC)")
aotpy.io.fits.verify_file(sys.argv[1], log_level=AOTFITSErrorLevel.PEDANTIC,
                          exception_level=AOTFITSErrorLevel.CRITICAL)
s = aotpy.AOSystem.read_from_file(sys.argv[1])
print(f"read: {s.ao_mode} {s.name!r}, {len(s.loops)} loops, {len(s.wavefront_correctors)} correctors, "
      f"slopes {s.wavefront_sensors[0].measurements.data.shape}, "
      f"commands {[l.commands.data.shape for l in s.loops]}")
