"""The KRC's side of the wire: writes ``<Rob>`` datagrams, checks ``<Sen>`` replies, writes DTrack2.

Written independently of ``rsi_controller.protocol`` on purpose (see docs/design.md section 2).
Values on the wire are in the KRC's units: mm and degrees.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from lxml import etree

from rsi_emulator.krc_files import Element

MAX_DATAGRAM = 65536
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")
EXTERNAL_AXES = ("E1", "E2", "E3", "E4", "E5", "E6")
CART = ("X", "Y", "Z", "A", "B", "C")

# Built-in SEND tags -> (XML element, attribute names); None attrs: a Delay-like scalar.
_BUILTINS: dict[str, tuple[str, tuple[str, ...]]] = {
    "DEF_RIst": ("RIst", CART),
    "DEF_RSol": ("RSol", CART),
    "DEF_AIPos": ("AIPos", AXES),
    "DEF_ASPos": ("ASPos", AXES),
    "DEF_EIPos": ("EIPos", EXTERNAL_AXES),
    "DEF_ESPos": ("ESPos", EXTERNAL_AXES),
    "DEF_Delay": ("Delay", ("D",)),
    "DEF_Tech.C1": ("TechC1", tuple(f"C1{i}" for i in range(1, 11))),
    "DEF_Tech.T1": ("TechT1", tuple(f"T1{i}" for i in range(1, 11))),
}

# A plain fixed-point decimal: what a KRC's parser takes. No exponent, no NaN/Inf, no hex.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)")
_INTEGER = re.compile(r"[+-]?[0-9]+")


@dataclass
class RobState:
    """What one packet reports. SI inputs; conversion to mm/deg happens here."""

    ipoc: int
    cart_actual: Sequence[float] = (0.0,) * 6  # x y z (m), A B C (rad)
    cart_setpoint: Sequence[float] = (0.0,) * 6
    axis_actual: Sequence[float] = (0.0,) * 6  # rad
    axis_setpoint: Sequence[float] = (0.0,) * 6
    delay: int = 0


class RobWriter:
    """Builds ``<Rob Type="KUKA">`` datagrams with exactly the configured SEND elements, IPOC last."""

    def __init__(
        self,
        send: Sequence[Element],
        extra_values: Mapping[str, float] | None = None,
        decimals: int = 4,
    ) -> None:
        self.decimals = decimals
        self.extra_values = dict(extra_values or {})
        # Plan: list of (element name, [(attr, source)]) or (element name, text source);
        # elements sharing a prefix (Digout.o1, Digout.o2) become one element, first position wins.
        self._plan: list[tuple[str, list[tuple[str, str]] | str]] = []
        grouped: dict[str, list[tuple[str, str]]] = {}
        for el in send:
            if el.tag in _BUILTINS:
                name, attrs = _BUILTINS[el.tag]
                self._plan.append((name, [(a, f"{el.tag}:{i}") for i, a in enumerate(attrs)]))
            elif "." in el.tag:
                name, attr = el.tag.split(".", 1)
                if name not in grouped:
                    grouped[name] = []
                    self._plan.append((name, grouped[name]))
                grouped[name].append((attr, el.tag))
            else:
                self._plan.append((el.tag, el.tag))
        # The built-in sources' "TAG:index" keys, split once (the packet is built every cycle).
        self._sources: dict[str, tuple[str, int]] = {}
        for _, spec in self._plan:
            if not isinstance(spec, str):
                for _, src in spec:
                    if ":" in src:
                        tag, idx = src.split(":")
                        self._sources[src] = (tag, int(idx))

    def build(self, state: RobState) -> bytes:
        d = self.decimals
        num = _formatter(d)
        degrees = math.degrees
        sources: dict[str, Sequence[float]] = {
            "DEF_RIst": _pose_mm_deg(state.cart_actual),
            "DEF_RSol": _pose_mm_deg(state.cart_setpoint),
            "DEF_AIPos": [degrees(a) for a in state.axis_actual],
            "DEF_ASPos": [degrees(a) for a in state.axis_setpoint],
        }
        parts = ['<Rob Type="KUKA">']
        for name, spec in self._plan:
            if isinstance(spec, str):
                parts.append(f"<{name}>{num(self.extra_values.get(spec, 0.0))}</{name}>")
                continue
            attrs = []
            for attr, src in spec:
                tag, idx = self._sources.get(src, (None, 0))
                if tag == "DEF_Delay":
                    text = str(int(state.delay))
                elif tag is not None:
                    values = sources.get(tag)
                    text = num(values[idx]) if values is not None else num(0.0)
                else:
                    text = num(self.extra_values.get(src, 0.0))
                attrs.append(f'{attr}="{text}"')
            parts.append(f"<{name} {' '.join(attrs)}/>")
        parts.append(f"<IPOC>{int(state.ipoc)}</IPOC></Rob>")
        return "".join(parts).encode("ascii")


def _pose_mm_deg(pose: Sequence[float]) -> tuple[float, ...]:
    """A Cartesian pose (m, rad) as the KRC writes it: X, Y, Z in mm, A, B, C in degrees."""
    deg = math.degrees
    return (pose[0] * 1e3, pose[1] * 1e3, pose[2] * 1e3, deg(pose[3]), deg(pose[4]), deg(pose[5]))


def _formatter(decimals: int) -> Callable[[float], str]:
    """``value`` with ``decimals`` places; a value that rounds to zero, negative or not, is
    written "0.0000". One per precision: this runs 24 times a packet."""
    fmt = _FORMATTERS.get(decimals)
    if fmt is None:
        pattern = f"%.{decimals}f"
        rounds_to_zero = (pattern % 0.0, "-" + pattern % 0.0)
        zero = "0." + "0" * decimals

        def fmt(value: float) -> str:
            text = pattern % value
            return zero if text in rounds_to_zero else text

        _FORMATTERS[decimals] = fmt
    return fmt


_FORMATTERS: dict[int, Callable[[float], str]] = {}


class ReplyError(Exception):
    """A reply the KRC rejects; ``reason`` goes into the KRC-style log line."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Reply:
    ipoc: int
    values: Mapping[str, float]  # by RECEIVE TAG, in the KRC's units (AK in degrees)


def _reply_parser() -> etree.XMLParser:
    return etree.XMLParser(
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_comments=True,
        remove_pis=True,
        recover=False,
    )


class SenReader:
    """Validates a ``<Sen>`` reply against the RECEIVE list as a KRC does."""

    def __init__(self, receive: Sequence[Element], sentype: str) -> None:
        self.receive = tuple(receive)
        self.sentype = sentype
        self._parser = _reply_parser()

    def parse(self, data: bytes) -> Reply:
        if len(data) > MAX_DATAGRAM:
            raise ReplyError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
        if b"<!" in data:
            raise ReplyError("DOCTYPE/ENTITY/CDATA not accepted")
        try:
            root = etree.fromstring(data, self._parser)
        except etree.XMLSyntaxError as exc:
            raise ReplyError(f"not well-formed XML: {exc}") from None
        if root.tag != "Sen":
            raise ReplyError(f"root element is <{root.tag}>, expected <Sen>")
        stype = next((v for k, v in root.attrib.items() if k.lower() == "type"), None)
        if stype != self.sentype:
            raise ReplyError(f"Sen Type is {stype!r}, expected SENTYPE {self.sentype!r}")
        children: dict[str, etree._Element] = {}
        for child in root:
            if not isinstance(child.tag, str):
                continue
            if child.tag in children:
                raise ReplyError(f"element <{child.tag}> appears twice")
            children[child.tag] = child
        ipoc_el = children.get("IPOC")
        if ipoc_el is None:
            raise ReplyError("IPOC missing")
        ipoc_text = (ipoc_el.text or "").strip()
        if not _INTEGER.fullmatch(ipoc_text):
            raise ReplyError(f"IPOC {ipoc_text!r} is not an integer")
        values: dict[str, float] = {}
        for el in self.receive:
            if "." in el.tag:
                name, attr = el.tag.split(".", 1)
                node = children.get(name)
                text = node.get(attr) if node is not None else None
            else:
                node = children.get(el.tag)
                text = (node.text or "").strip() if node is not None else None
            if text is None:
                raise ReplyError(f"RECEIVE element {el.tag} missing")
            values[el.tag] = _check_value(el, text.strip())
        return Reply(ipoc=int(ipoc_text), values=values)


def _check_value(el: Element, text: str) -> float:
    if el.type == "STRING":
        return 0.0
    if el.type in ("LONG", "BOOL"):
        if not _INTEGER.fullmatch(text):
            raise ReplyError(f"{el.tag}={text!r} is not an integer ({el.type})")
        value = int(text)
        if el.type == "BOOL" and value not in (0, 1):
            raise ReplyError(f"{el.tag}={text!r} is not 0 or 1 (BOOL)")
        return float(value)
    if not _DECIMAL.fullmatch(text):
        raise ReplyError(f"{el.tag}={text!r} is not a plain decimal")
    value = float(text)
    if not math.isfinite(value):
        raise ReplyError(f"{el.tag}={text!r} is not finite")
    return value


def dtrack_frame(
    frame: int,
    timestamp_s: float,
    body_id: int,
    quality: float,
    position_m: Sequence[float] | None,
    rotation: Sequence[Sequence[float]] | None,
) -> bytes:
    """One DTrack2 ASCII datagram: ``fr``, ``ts``, ``6d`` (position mm, rotation column-major).

    ``position_m``/``rotation`` None: the body is not tracked (``6d 0``), as DTrack reports it.
    """
    lines = [f"fr {frame}", f"ts {timestamp_s:.6f}"]
    if position_m is None or rotation is None:
        lines.append("6d 0")
    else:
        pos = " ".join(f"{p * 1000.0:.3f}" for p in position_m)
        rot = " ".join(f"{rotation[i][j]:.6f}" for j in range(3) for i in range(3))
        lines.append(f"6d 1 [{body_id} {quality:.3f}][{pos}][{rot}]")
    return ("\r\n".join(lines) + "\r\n").encode("ascii")
