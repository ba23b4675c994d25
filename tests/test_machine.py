"""``c3f._machine.cpuinfo_field``: a field of ``/proc/cpuinfo``'s format, read back."""

from c3f._machine import cpuinfo_field

# Two processors, as Linux lists them: tab-padded keys, the first processor's line is the answer.
CPUINFO = """processor\t: 0
model name\t: Example CPU @ 2.00GHz
flags\t\t: fpu sse2 avx2 avx512f
flags_extra\t: not this one

processor\t: 1
model name\t: Another CPU
flags\t\t: fpu
"""


def test_a_field_is_the_first_processors_value(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(CPUINFO)
    assert cpuinfo_field("model name", str(info)) == "Example CPU @ 2.00GHz"
    assert cpuinfo_field("flags", str(info)) == "fpu sse2 avx2 avx512f"
    assert cpuinfo_field("flag", str(info)) is None  # a whole key, not a prefix


def test_no_file_or_no_field_is_none(tmp_path):
    assert cpuinfo_field("flags", str(tmp_path / "absent")) is None
    (tmp_path / "empty").write_text("")
    assert cpuinfo_field("flags", str(tmp_path / "empty")) is None
