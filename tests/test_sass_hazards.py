"""tests/sass_hazards.py on SASS loops written out by hand: a write into the A fragment or the accumulator of an HGMMA
that the last ``WARPGROUP.DEPBAR`` leaves in flight is found, across the loop's back edge too; one after a wait
that retires it, or into an operand read from shared memory, is not. How many HGMMAs a loop keeps in flight."""

import pytest
from sass_hazards import hazards, max_in_flight

LOOP = """
.L_x_7:
        /*0010*/                   {prologue}
        /*0020*/                   WARPGROUP.ARRIVE ;
        /*0030*/                   HGMMA.64x256x16.F32 R24, {a}, gdesc[UR20].tnspB, R24, gsb0 ;
        /*0040*/                   WARPGROUP.DEPBAR.LE gsb0, {left} ;
        /*0050*/                   {epilogue}
        /*0060*/              @!P0 BRA `(.L_x_7) ;
"""


def _loop(a="R152", left="0x1", prologue="LDSM.16.M88.4 R152, [R228+UR12+0x18000] ;", epilogue="NOP ;"):
    return LOOP.format(a=a, left=left, prologue=prologue, epilogue=epilogue)


@pytest.mark.parametrize("sass,found", [
    (_loop(), 1),                                           # next iteration's LDSM into a pending A fragment
    (_loop(left="0x0"), 0),                                 # the wait retires the MMA first
    (_loop(prologue="NOP ;", epilogue="FMUL R30, R30, 2 ;"), 1),      # the pending accumulator (R24..R151)
    (_loop(prologue="NOP ;", epilogue="IMAD.WIDE R23, R1, 0x4, R2 ;"), 1),    # two registers: R23 and R24
    (_loop(prologue="NOP ;", epilogue="IMAD.WIDE R22, R1, 0x4, R2 ;"), 0),    # R22 and R23: neither held
    (_loop(a="gdesc[UR16]"), 0),                            # A from shared memory: only the accumulator is held
    (_loop(prologue="NOP ;", epilogue="STS [R152], R9 ;"), 0),   # a store reads R152, writes no register
    (_loop().replace("@!P0 BRA `(.L_x_7)", "@!P0 BRA `(.L_x_9)"), 0),   # no back edge: no loop
])
def test_hazards(sass, found):
    assert len(hazards(sass)) == found


_SECOND = "        /*0048*/                   HGMMA.64x256x16.F32 R24, R160, gdesc[UR24].tnspB, R24, gsb0 ;\n" \
          "        /*0049*/                   WARPGROUP.DEPBAR.LE gsb0, {left2} ;\n"
_TWO = _loop(left="{left1}").replace("        /*0050*/", _SECOND + "        /*0050*/")


@pytest.mark.parametrize("left1,left2,most", [
    ("0x0", "0x0", 1),      # serialised: each HGMMA waited for before the next
    ("0x1", "0x1", 2),      # one left in flight after each: two pending at the second issue
    ("0x1", "0x0", 2),
    ("0x2", "0x2", 3),      # across the back edge: the first HGMMA of the next pass finds two pending
])
def test_max_in_flight(left1, left2, most):
    assert max_in_flight(_TWO.format(left1=left1, left2=left2)) == most


def test_max_in_flight_without_hgmma():
    assert max_in_flight(_loop().replace("HGMMA", "IMMA")) == 0


def test_a_committed_group_stays_pending_whole():
    """Four HGMMAs committed as one group (only the last marked gsb0): ``DEPBAR.LE 1`` leaves all four in flight,
    so the next iteration's write into the first one's A fragment is a hazard, and eight are pending at once."""
    group = "".join(f"        /*00{30 + i}*/                   HGMMA.64x256x16.F32 R24, R{152 + 4 * i}, gdesc[UR20]"
                    f".tnspB, R24{', gsb0' if i == 3 else ''} ;\n" for i in range(4))
    sass = _loop().replace(
        "        /*0030*/                   HGMMA.64x256x16.F32 R24, R152, gdesc[UR20].tnspB, R24, gsb0 ;\n", group)
    assert len(hazards(sass)) == 1 and max_in_flight(sass) == 8
    assert hazards(sass.replace("DEPBAR.LE gsb0, 0x1", "DEPBAR.LE gsb0, 0x0")) == []
