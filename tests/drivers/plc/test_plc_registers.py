"""Register map, bit definitions and strict encode/decode (pure, no I/O)."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cellctl.faults import ConfigInvalid, PlcRegisterInvalid
from drivers.plc.interface import PlcOutputs
from drivers.plc.registers import (
    CellStatus,
    InputImage,
    OutputImage,
    PlcCommand,
    PlcStatus,
    RegisterMap,
    decode_cell_status,
    decode_commands,
    decode_counter,
    decode_input_block,
    decode_output_block,
    decode_plc_status,
    decode_recipe,
    encode_input_block,
    encode_output_block,
)


def test_default_map_is_design_section_5() -> None:
    r = RegisterMap()
    assert (r.command, r.plc_status, r.plc_heartbeat, r.recipe) == (0, 1, 2, 3)
    assert (r.state_code, r.fault_code, r.cell_status, r.cell_heartbeat, r.groups_delivered, r.last_cycle_ms) == (
        100,
        101,
        102,
        103,
        104,
        105,
    )
    assert (r.input_start, r.input_count, r.output_start, r.output_count) == (0, 4, 100, 6)
    assert r.name_of(102) == "cell_status" and r.name_of(50) == "unmapped"


def test_bit_definitions_are_design_section_5() -> None:
    commands = (PlcCommand.START, PlcCommand.CYCLE_STOP, PlcCommand.RESET, PlcCommand.HALT)
    assert [int(b) for b in commands] == [1, 2, 4, 8]
    assert [int(b) for b in PlcStatus] == [1, 2, 4, 8]
    assert [b.name for b in PlcStatus] == ["SAFETY_OK", "PALLET_PRESENT", "OUTFEED_READY", "NEW_PALLET"]
    assert [int(b) for b in CellStatus] == [1, 2, 4, 8, 16, 32]
    assert [b.name for b in CellStatus] == [
        "READY",
        "BUSY",
        "HOLDING_LOAD",
        "PALLET_EMPTY",
        "RESET_REQUIRED",
        "AT_HOME",
    ]


def test_map_is_configurable() -> None:
    r = RegisterMap(command=10, plc_status=11, plc_heartbeat=12, recipe=13, state_code=0, fault_code=1,
                    cell_status=2, cell_heartbeat=3, groups_delivered=4, last_cycle_ms=5)  # fmt: skip
    assert (r.input_start, r.output_start) == (10, 0)
    # Order inside a block is free as long as the block is contiguous.
    r2 = RegisterMap(command=3, recipe=0)
    assert r2.input_start == 0


def test_overlapping_addresses_are_refused() -> None:
    with pytest.raises(ConfigInvalid, match="overlap at address 101"):
        RegisterMap(state_code=101)
    with pytest.raises(ConfigInvalid, match="overlap at address 2"):
        RegisterMap(state_code=2, fault_code=3, cell_status=4, cell_heartbeat=5, groups_delivered=6, last_cycle_ms=7)


def test_gapped_block_and_bad_address_are_refused() -> None:
    with pytest.raises(ConfigInvalid, match=r"input block .* not contiguous"):
        RegisterMap(recipe=9)
    with pytest.raises(ConfigInvalid, match=r"0\.\.65535"):
        RegisterMap(last_cycle_ms=70000)
    with pytest.raises(ConfigInvalid, match=r"0\.\.65535"):
        RegisterMap(command=-1)


@pytest.mark.parametrize(
    ("fn", "value", "address", "name"),
    [
        (decode_commands, 0x10, 0, "command"),
        (decode_commands, 0x8000, 0, "command"),
        (decode_plc_status, 0x30, 1, "plc_status"),
        (decode_cell_status, 0x40, 102, "cell_status"),
    ],
)
def test_undefined_bits_raise_naming_the_register(fn, value: int, address: int, name: str) -> None:
    with pytest.raises(PlcRegisterInvalid, match=rf"register {address} \({name}\).*undefined bits") as info:
        fn(value)
    assert info.value.context["address"] == address
    assert info.value.code == 3


@pytest.mark.parametrize("value", [-1, 65536, 1.5, True, "3"])
def test_counter_outside_a_word_raises(value: object) -> None:
    with pytest.raises(PlcRegisterInvalid, match=r"register 104 \(groups_delivered\)"):
        decode_counter(value, "groups_delivered", address=104)  # type: ignore[arg-type]


def test_recipe_checked_against_table() -> None:
    assert decode_recipe(7) == 7
    assert decode_recipe(2, {1, 2}) == 2
    assert decode_recipe(2, {1: "kraft", 2: "printed"}) == 2
    with pytest.raises(PlcRegisterInvalid, match=r"register 3 \(recipe\) = 9: unknown recipe"):
        decode_recipe(9, {1, 2})


def test_input_block_uses_the_configured_addresses() -> None:
    r = RegisterMap(command=3, plc_status=2, plc_heartbeat=1, recipe=0)
    image = decode_input_block([5, 77, int(PlcStatus.SAFETY_OK), int(PlcCommand.HALT)], r)
    assert image == InputImage(commands=PlcCommand.HALT, status=PlcStatus.SAFETY_OK, heartbeat=77, recipe=5)
    with pytest.raises(PlcRegisterInvalid, match=r"register 3 \(command\)"):
        decode_input_block([5, 77, 1, 0x100], r)
    with pytest.raises(PlcRegisterInvalid, match="3 words, expected 4"):
        decode_input_block([0, 0, 0], r)


def test_output_fault_code_checked_against_known_codes() -> None:
    words = encode_output_block(OutputImage(fault_code=4))
    assert decode_output_block(words, fault_codes={1, 4}).fault_code == 4
    with pytest.raises(PlcRegisterInvalid, match=r"register 101 \(fault_code\) = 4: unknown fault code"):
        decode_output_block(words, fault_codes={1})


def test_encode_output_refuses_negative_and_saturates_cycle_time() -> None:
    with pytest.raises(PlcRegisterInvalid, match=r"register 104 \(groups_delivered\) = -1"):
        encode_output_block(OutputImage(groups_delivered=-1))
    with pytest.raises(PlcRegisterInvalid, match=r"register 100 \(state_code\) = 65536"):
        encode_output_block(OutputImage(state_code=65536))
    with pytest.raises(PlcRegisterInvalid, match=r"register 105 \(last_cycle_ms\) = -5"):
        encode_output_block(OutputImage(last_cycle_ms=-5))
    assert encode_output_block(OutputImage(last_cycle_ms=100_000))[5] == 65535


words_ = st.integers(0, 0xFFFF)


@given(
    cmd=st.integers(0, 15), status=st.integers(0, 15), hb=words_, recipe=words_,
    perm=st.permutations([0, 1, 2, 3]), base=st.integers(0, 1000),
)  # fmt: skip
def test_input_block_round_trip(cmd: int, status: int, hb: int, recipe: int, perm: list[int], base: int) -> None:
    r = RegisterMap(command=base + perm[0], plc_status=base + perm[1], plc_heartbeat=base + perm[2],
                    recipe=base + perm[3], state_code=2000, fault_code=2001, cell_status=2002, cell_heartbeat=2003,
                    groups_delivered=2004, last_cycle_ms=2005)  # fmt: skip
    image = InputImage(commands=PlcCommand(cmd), status=PlcStatus(status), heartbeat=hb, recipe=recipe)
    words = encode_input_block(image, r)
    assert words[perm[0]] == cmd and words[perm[2]] == hb
    assert decode_input_block(words, r) == image


@given(state=words_, fault=words_, status=st.integers(0, 63), hb=words_, groups=words_, cycle=words_)
def test_output_block_round_trip(state: int, fault: int, status: int, hb: int, groups: int, cycle: int) -> None:
    image = OutputImage(state, fault, CellStatus(status), hb, groups, cycle)
    words = encode_output_block(image)
    assert words == [state, fault, status, hb, groups, cycle]
    assert decode_output_block(words) == image
    outputs = PlcOutputs.from_image(image)
    assert outputs.status == CellStatus(status)
    assert outputs.image(hb) == image


@given(value=words_)
def test_flag_decode_accepts_exactly_the_defined_bits(value: int) -> None:
    for fn, mask in ((decode_commands, 0xF), (decode_plc_status, 0xF), (decode_cell_status, 0x3F)):
        if value & ~mask:
            with pytest.raises(PlcRegisterInvalid):
                fn(value)
        else:
            assert int(fn(value)) == value


def test_plc_outputs_fields_match_design() -> None:
    names = [f.name for f in dataclasses.fields(PlcOutputs)]
    assert names == ["state_code", "fault_code", "ready", "busy", "holding_load", "pallet_empty", "reset_required",
                     "at_home", "groups_delivered", "last_cycle_ms"]  # fmt: skip


def test_config_schema_defaults_agree_with_the_register_map() -> None:
    # cellctl/wiring.py maps the [plc.registers] names onto RegisterMap; their defaults must be the same map.
    from cellctl.settings import PlcRegisters

    s = PlcRegisters()
    assert RegisterMap(
        command=s.commands, plc_status=s.status, plc_heartbeat=s.heartbeat, recipe=s.recipe, state_code=s.state,
        fault_code=s.fault, cell_status=s.cell_status, cell_heartbeat=s.cell_heartbeat,
        groups_delivered=s.groups_delivered, last_cycle_ms=s.last_cycle_ms,
    ) == RegisterMap()  # fmt: skip
