"""C core of the emulator: the per-joint law of Albu-Schaeffer & Hirzinger.

``joint_law.c`` is the one source of eq. (6); it is compiled into a floating
point reference (``jlf_*``) and an integer-only fixed-point variant
(``jlq_*``).  The compiled cffi module is private (``c_kernels._joint_law``);
use it through ``joint_dsp.kernel``.
"""
from pathlib import Path

SOURCE_DIR = Path(__file__).resolve().parent
"""Where the C sources are installed (tests compile them with sanitizers)."""
