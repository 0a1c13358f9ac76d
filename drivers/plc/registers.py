"""The PLC register map (DESIGN.md section 5), its bit definitions and strict encode/decode.

All registers are Modbus holding registers (function codes 3 and 16), 16-bit unsigned, addressed 0-based as
they go on the wire (``mbpoll`` shows them 1-based unless given ``-0``). The PLC owns the input block
(PLC -> cell, default 0..3); the cell owns the output block (cell -> PLC, default 100..105). Each block must be
contiguous so the driver moves it with one request per poll cycle.

Every decode function checks the value against its meaning and raises `PlcRegisterInvalid` naming the register
(address and name) and the offending value; encode functions check what the cell is about to write the same way.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Collection, Sequence
from dataclasses import dataclass

from cellctl.faults import ConfigInvalid, PlcRegisterInvalid

WORD_MAX = 0xFFFF

INPUT_FIELDS = ("command", "plc_status", "plc_heartbeat", "recipe")
OUTPUT_FIELDS = ("state_code", "fault_code", "cell_status", "cell_heartbeat", "groups_delivered", "last_cycle_ms")


class PlcCommand(enum.IntFlag):
    """Command bits in the PLC's command register (default address 0)."""

    START = 1 << 0
    CYCLE_STOP = 1 << 1
    RESET = 1 << 2
    HALT = 1 << 3


class PlcStatus(enum.IntFlag):
    """Status bits in the PLC's status register (default address 1)."""

    SAFETY_OK = 1 << 0
    PALLET_PRESENT = 1 << 1
    OUTFEED_READY = 1 << 2
    NEW_PALLET = 1 << 3


class CellStatus(enum.IntFlag):
    """Status bits the cell writes to its status register (default address 102)."""

    READY = 1 << 0
    BUSY = 1 << 1
    HOLDING_LOAD = 1 << 2
    PALLET_EMPTY = 1 << 3
    RESET_REQUIRED = 1 << 4
    AT_HOME = 1 << 5


def _all_bits(flag: type[enum.IntFlag]) -> int:
    mask = 0
    for member in flag:
        mask |= int(member)
    return mask


@dataclass(frozen=True)
class RegisterMap:
    """Holding-register addresses (0-based, as on the wire) of every PLC <-> cell register.

    Args:
        command: PLC -> cell command bits (`PlcCommand`).
        plc_status: PLC -> cell status bits (`PlcStatus`).
        plc_heartbeat: PLC -> cell heartbeat counter (changes at least every 100 ms).
        recipe: PLC -> cell recipe number (bag type).
        state_code: cell -> PLC state code of the cell's state machine.
        fault_code: cell -> PLC active fault code, 0 for none (README fault table).
        cell_status: cell -> PLC status bits (`CellStatus`).
        cell_heartbeat: cell -> PLC heartbeat, incremented by the driver every poll cycle.
        groups_delivered: cell -> PLC groups delivered on this pallet.
        last_cycle_ms: cell -> PLC last cycle time in ms (saturates at 65535).

    Raises:
        ConfigInvalid: an address outside 0..65535, two registers on one address, or a block that is not
            contiguous (each block must move in one Modbus request).
    """

    command: int = 0
    plc_status: int = 1
    plc_heartbeat: int = 2
    recipe: int = 3
    state_code: int = 100
    fault_code: int = 101
    cell_status: int = 102
    cell_heartbeat: int = 103
    groups_delivered: int = 104
    last_cycle_ms: int = 105

    def __post_init__(self) -> None:
        seen: dict[int, str] = {}
        for f in dataclasses.fields(self):
            addr = getattr(self, f.name)
            if isinstance(addr, bool) or not isinstance(addr, int) or not 0 <= addr <= WORD_MAX:
                raise ConfigInvalid(f"register map: {f.name} = {addr!r} is not an address in 0..65535", key=f.name)
            if addr in seen:
                raise ConfigInvalid(
                    f"register map: {f.name} and {seen[addr]} overlap at address {addr}", key=f.name, address=addr
                )
            seen[addr] = f.name
        for block, names in (("input", INPUT_FIELDS), ("output", OUTPUT_FIELDS)):
            addrs = sorted(getattr(self, n) for n in names)
            if addrs != list(range(addrs[0], addrs[0] + len(addrs))):
                raise ConfigInvalid(
                    f"register map: the {block} block {dict((n, getattr(self, n)) for n in names)} is not contiguous",
                    key=block,
                )

    @property
    def input_start(self) -> int:
        """First address of the PLC -> cell block."""
        return min(int(getattr(self, n)) for n in INPUT_FIELDS)

    @property
    def input_count(self) -> int:
        """Words in the PLC -> cell block."""
        return len(INPUT_FIELDS)

    @property
    def output_start(self) -> int:
        """First address of the cell -> PLC block."""
        return min(int(getattr(self, n)) for n in OUTPUT_FIELDS)

    @property
    def output_count(self) -> int:
        """Words in the cell -> PLC block."""
        return len(OUTPUT_FIELDS)

    def name_of(self, address: int) -> str:
        """The register name at this address, or ``"unmapped"``."""
        for f in dataclasses.fields(self):
            if getattr(self, f.name) == address:
                return f.name
        return "unmapped"


@dataclass(frozen=True)
class InputImage:
    """The decoded PLC -> cell block."""

    commands: PlcCommand
    status: PlcStatus
    heartbeat: int
    recipe: int


@dataclass(frozen=True)
class OutputImage:
    """The decoded cell -> PLC block."""

    state_code: int = 0
    fault_code: int = 0
    status: CellStatus = CellStatus(0)  # noqa: RUF009 (an immutable int flag)
    heartbeat: int = 0
    groups_delivered: int = 0
    last_cycle_ms: int = 0


def _where(name: str, address: int | None) -> str:
    return f"register {address} ({name})" if address is not None else f"register {name}"


def _check_word(value: object, name: str, address: int | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise PlcRegisterInvalid(
            f"{_where(name, address)} = {value!r}: not an integer", register=name, address=address, value=repr(value)
        )
    if not 0 <= value <= WORD_MAX:
        raise PlcRegisterInvalid(
            f"{_where(name, address)} = {value}: outside 0..65535", register=name, address=address, value=value
        )
    return value


def _decode_flags(value: object, flag: type[enum.IntFlag], name: str, address: int | None) -> enum.IntFlag:
    word = _check_word(value, name, address)
    mask = _all_bits(flag)
    if word & ~mask:
        defined = "|".join(m.name or "?" for m in flag)
        raise PlcRegisterInvalid(
            f"{_where(name, address)} = 0x{word:04x}: undefined bits 0x{word & ~mask:04x} set (defined: {defined})",
            register=name,
            address=address,
            value=word,
        )
    return flag(word)


def decode_commands(value: int, *, address: int | None = 0) -> PlcCommand:
    """The command bits of the PLC's command register.

    Raises:
        PlcRegisterInvalid: the value is not a 16-bit word or has undefined bits set.
    """
    return PlcCommand(_decode_flags(value, PlcCommand, "command", address))


def decode_plc_status(value: int, *, address: int | None = 1) -> PlcStatus:
    """The status bits of the PLC's status register.

    Raises:
        PlcRegisterInvalid: the value is not a 16-bit word or has undefined bits set.
    """
    return PlcStatus(_decode_flags(value, PlcStatus, "plc_status", address))


def decode_cell_status(value: int, *, address: int | None = 102) -> CellStatus:
    """The status bits of the cell's status register.

    Raises:
        PlcRegisterInvalid: the value is not a 16-bit word or has undefined bits set.
    """
    return CellStatus(_decode_flags(value, CellStatus, "cell_status", address))


def decode_counter(value: int, name: str, *, address: int | None = None) -> int:
    """A 16-bit unsigned counter (heartbeats, groups delivered, cycle time).

    Raises:
        PlcRegisterInvalid: negative, above 65535 or not an integer.
    """
    return _check_word(value, name, address)


def decode_recipe(value: int, recipes: Collection[int] | None = None, *, address: int | None = 3) -> int:
    """The recipe number, checked against the recipe table when one is given.

    Args:
        value: the register word.
        recipes: known recipe numbers (a set, or a mapping keyed by number); None accepts any word.
        address: for the error message.

    Raises:
        PlcRegisterInvalid: not a 16-bit word, or not in `recipes`.
    """
    word = _check_word(value, "recipe", address)
    if recipes is not None and word not in recipes:
        raise PlcRegisterInvalid(
            f"{_where('recipe', address)} = {word}: unknown recipe (known: {sorted(recipes)})",
            register="recipe",
            address=address,
            value=word,
        )
    return word


def decode_input_block(
    words: Sequence[int], registers: RegisterMap = RegisterMap(), recipes: Collection[int] | None = None
) -> InputImage:
    """Decode the PLC -> cell block as read from `registers.input_start`.

    Raises:
        PlcRegisterInvalid: wrong length, or any register outside its meaning.
    """
    if len(words) != registers.input_count:
        raise PlcRegisterInvalid(
            f"input block at {registers.input_start}: {len(words)} words, expected {registers.input_count}",
            address=registers.input_start,
        )
    r, s = registers, registers.input_start
    return InputImage(
        commands=decode_commands(words[r.command - s], address=r.command),
        status=decode_plc_status(words[r.plc_status - s], address=r.plc_status),
        heartbeat=decode_counter(words[r.plc_heartbeat - s], "plc_heartbeat", address=r.plc_heartbeat),
        recipe=decode_recipe(words[r.recipe - s], recipes, address=r.recipe),
    )


def encode_input_block(image: InputImage, registers: RegisterMap = RegisterMap()) -> list[int]:
    """The PLC -> cell block as words from `registers.input_start` (the simulator's side).

    Raises:
        PlcRegisterInvalid: any field outside its meaning.
    """
    r, s = registers, registers.input_start
    words = [0] * registers.input_count
    words[r.command - s] = int(decode_commands(int(image.commands), address=r.command))
    words[r.plc_status - s] = int(decode_plc_status(int(image.status), address=r.plc_status))
    words[r.plc_heartbeat - s] = decode_counter(image.heartbeat, "plc_heartbeat", address=r.plc_heartbeat)
    words[r.recipe - s] = decode_recipe(image.recipe, address=r.recipe)
    return words


def decode_output_block(
    words: Sequence[int], registers: RegisterMap = RegisterMap(), fault_codes: Collection[int] | None = None
) -> OutputImage:
    """Decode the cell -> PLC block as read from `registers.output_start` (the PLC's side).

    Args:
        words: the block.
        registers: the map.
        fault_codes: known fault codes; None accepts any word. 0 (no fault) is always accepted.

    Raises:
        PlcRegisterInvalid: wrong length, or any register outside its meaning.
    """
    if len(words) != registers.output_count:
        raise PlcRegisterInvalid(
            f"output block at {registers.output_start}: {len(words)} words, expected {registers.output_count}",
            address=registers.output_start,
        )
    r, s = registers, registers.output_start
    fault = decode_counter(words[r.fault_code - s], "fault_code", address=r.fault_code)
    if fault_codes is not None and fault != 0 and fault not in fault_codes:
        raise PlcRegisterInvalid(
            f"register {r.fault_code} (fault_code) = {fault}: unknown fault code",
            register="fault_code",
            address=r.fault_code,
            value=fault,
        )
    return OutputImage(
        state_code=decode_counter(words[r.state_code - s], "state_code", address=r.state_code),
        fault_code=fault,
        status=decode_cell_status(words[r.cell_status - s], address=r.cell_status),
        heartbeat=decode_counter(words[r.cell_heartbeat - s], "cell_heartbeat", address=r.cell_heartbeat),
        groups_delivered=decode_counter(words[r.groups_delivered - s], "groups_delivered", address=r.groups_delivered),
        last_cycle_ms=decode_counter(words[r.last_cycle_ms - s], "last_cycle_ms", address=r.last_cycle_ms),
    )


def encode_output_block(image: OutputImage, registers: RegisterMap = RegisterMap()) -> list[int]:
    """The cell -> PLC block as words from `registers.output_start`.

    `last_cycle_ms` saturates at 65535 (a cycle longer than 65.5 s is reported as 65535); every other field must
    already fit.

    Raises:
        PlcRegisterInvalid: a field negative, above 65535, not an integer, or status with undefined bits.
    """
    r, s = registers, registers.output_start
    cycle_ms = image.last_cycle_ms
    if isinstance(cycle_ms, int) and not isinstance(cycle_ms, bool) and cycle_ms > WORD_MAX:
        cycle_ms = WORD_MAX
    words = [0] * registers.output_count
    words[r.state_code - s] = decode_counter(image.state_code, "state_code", address=r.state_code)
    words[r.fault_code - s] = decode_counter(image.fault_code, "fault_code", address=r.fault_code)
    words[r.cell_status - s] = int(decode_cell_status(int(image.status), address=r.cell_status))
    words[r.cell_heartbeat - s] = decode_counter(image.heartbeat, "cell_heartbeat", address=r.cell_heartbeat)
    words[r.groups_delivered - s] = decode_counter(
        image.groups_delivered, "groups_delivered", address=r.groups_delivered
    )
    words[r.last_cycle_ms - s] = decode_counter(cycle_ms, "last_cycle_ms", address=r.last_cycle_ms)
    return words
