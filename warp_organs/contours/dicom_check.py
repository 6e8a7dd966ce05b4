"""The byte-structure check of DICOM files (:func:`check_dicom_bytes`), run before pydicom parses them.

pydicom reads a file that ends inside an element or sequence without complaint (a cut value,
fewer items). :func:`check_dicom_bytes` walks the bytes the way pydicom splits them into data
elements and raises :class:`~warp_organs.errors.ContourError` naming the byte offset and the
chain of enclosing elements when an element, item or sequence is incomplete or does not fit what
holds it. :func:`warp_organs.contours.rtstruct.read_dicom` runs it on every file it reads.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from ..errors import ContourError

__all__ = ["check_dicom_bytes", "DicomLayout"]

# ============================================================================ byte structure check
_VR32 = frozenset(b"OB OD OF OL OV OW SQ SV UC UN UR UT UV".split())
"""Explicit VRs with a 2-byte reserved field and a 4-byte length."""
_VR16 = frozenset(b"AE AS AT CS DA DS DT FL FD IS LO LT PN SH SL SS ST TM UI UL US".split())
"""Explicit VRs with a 2-byte length."""
_ITEM, _ITEM_END, _SEQ_END = 0xFFFEE000, 0xFFFEE00D, 0xFFFEE0DD
_UNDEFINED = 0xFFFFFFFF
_NO_END = 1 << 62
"""``end`` of a data set or sequence bounded only by the end of the file (no declared length)."""
_MAX_DEPTH = 64
"""Deepest sequence nesting accepted (real structure sets nest about 5 levels)."""
_TS_IMPLICIT, _TS_EXPLICIT_BE, _TS_DEFLATED = "1.2.840.10008.1.2", "1.2.840.10008.1.2.2", "1.2.840.10008.1.2.1.99"


class DicomLayout(NamedTuple):
    """What :func:`check_dicom_bytes` learnt about a file."""

    size: int
    """File size [bytes]."""
    last_tag: int | None
    """Tag of the last top-level data element (None when the data set is empty)."""


def _tag_name(tag: int) -> str:
    """``ContourData (3006,0050)``, ``private element (0009,0010)``, ``element (abcd,0012)``."""
    from pydicom.datadict import keyword_for_tag

    g, e = tag >> 16, tag & 0xFFFF
    try:
        kw = keyword_for_tag(tag)
    except Exception:  # noqa: BLE001  an odd tag the dictionary cannot look up
        kw = ""
    return f"{kw or ('private element' if g % 2 else 'element')} ({g:04X},{e:04X})"


class _Walk:
    """Walk the data elements of DICOM bytes, checking that every length fits its container.

    Mirrors how pydicom splits a file into elements (explicit/implicit VR heuristics, undefined
    lengths), so that a file this accepts is parsed by pydicom into the same elements; raises a
    ContourError naming the byte offset and the enclosing element chain otherwise.
    """

    def __init__(self, buf, path, *, note: str = ""):
        self.b = buf
        self.n = len(buf)
        self.path = path
        self.note = note
        self.ctx: list[str] = []
        self.vr_cache: dict[int, str | None] = {}
        self.top_count = 0
        """Top-level data elements walked so far."""
        self.ts: str | None = None
        """TransferSyntaxUID (0002,0010) of the file meta information, once walked."""

    # -------------------------------------------------------------- errors
    def _where(self, extra: str | None = None) -> str:
        parts = self.ctx + ([extra] if extra else [])
        if len(parts) > 12:  # a (corrupt) deep nesting: the innermost levels say enough
            parts = [f"{len(parts) - 10} more levels"] + parts[-10:]
        return " of ".join(reversed(parts)) if parts else "the top-level data set"

    def truncated(self, extra: str | None = None, detail: str = "") -> ContourError:
        return ContourError(f"truncated or corrupt DICOM file: {self.path} (ends at byte {self.n}{self.note} inside "
                            f"{self._where(extra)}{detail}); the file was cut short (an interrupted copy, "
                            f"download or export?): copy or export it again")

    def corrupt(self, pos: int, detail: str, extra: str | None = None) -> ContourError:
        return ContourError(f"truncated or corrupt DICOM file: {self.path} (at byte {pos}{self.note} inside "
                            f"{self._where(extra)}: {detail}); the file is damaged: copy or export it again")

    def need(self, q: int, end: int, pos: int, extra: str | None = None, detail: str = "") -> None:
        """Bytes up to ``q`` are needed within a container ending at ``end``."""
        if q > end and end != _NO_END:
            raise self.corrupt(pos, f"{extra or 'the element'} runs to byte {q}, past the end of its "
                                    f"container at byte {end}")
        if q > self.n:
            raise self.truncated(extra, detail)

    # -------------------------------------------------------------- pieces
    def _dict_vr(self, tag: int) -> str | None:
        vr = self.vr_cache.get(tag, "")
        if vr == "":
            from pydicom.datadict import dictionary_VR

            try:
                vr = str(dictionary_VR(tag))
            except Exception:  # noqa: BLE001  KeyError for private and unknown tags
                vr = None
            self.vr_cache[tag] = vr
        return vr

    def looks_implicit(self, p: int, assumed: bool) -> bool:
        """pydicom's guess of the encoding of a data set starting at ``p`` (``_is_implicit_vr``)."""
        if p + 6 > self.n:
            return assumed
        b0, b1 = self.b[p + 4], self.b[p + 5]
        return not (0x40 < b0 < 0x5B and 0x40 < b1 < 0x5B)

    def dataset(self, p: int, end: int, *, implicit: bool, le: bool, kind: str, stop_group: int | None = None,
                depth: int = 0) -> tuple[int, int | None]:
        """Walk one data set from ``p``; returns (position after it, last tag).

        ``kind``: "top" (ends at the end of the file, or at the first tag outside ``stop_group``),
        "defined" (an item of defined length ending exactly at ``end``) or "undefined" (an item
        ending at its item delimiter, within ``end``).
        """
        b, n = self.b, self.n
        e = "<" if le else ">"
        u_tag = struct.Struct(e + "HH").unpack_from
        u_h = struct.Struct(e + "H").unpack_from
        u_l = struct.Struct(e + "L").unpack_from
        lim = min(n, end)
        seen: set[int] = set()
        last = None
        while True:
            if p == end and kind != "undefined":
                return p, last
            if p >= n:
                if kind == "undefined":
                    raise self.truncated(None, ", which has no item delimiter (FFFE,E00D)")
                if kind == "defined":
                    raise self.truncated(None, f", which declares bytes up to byte {end}")
                return p, last
            if p == end:  # an undefined-length item reached the end of what holds it
                raise self.corrupt(p, f"no item delimiter (FFFE,E00D) before the end of the enclosing element "
                                      f"at byte {end}")
            if p + 4 > lim:
                self.need(p + 4, end, p, f"the header of an element at byte {p}")
            g, el = u_tag(b, p)
            tag = g << 16 | el
            if stop_group is not None and g != stop_group:
                return p, last
            if p + 8 > lim:
                self.need(p + 8, end, p, f"the header of {_tag_name(tag)}")
            if g == 0xFFFE:
                if tag == _ITEM_END and (kind == "undefined" or (kind == "defined" and p + 8 == end)):
                    return p + 8, last
                if tag == _ITEM_END:
                    raise self.corrupt(p, "an item delimiter (FFFE,E00D) outside an item of undefined length")
                raise self.corrupt(p, f"a delimiter tag ({g:04X},{el:04X}) where a data element was expected")
            explicit = None
            if implicit:
                length, v = u_l(b, p + 4)[0], p + 8
            else:
                raw_vr = b[p + 4:p + 6]
                if raw_vr in _VR16:
                    length, v, explicit = u_h(b, p + 6)[0], p + 8, raw_vr
                elif raw_vr in _VR32:
                    if p + 12 > lim:
                        self.need(p + 12, end, p, f"the header of {_tag_name(tag)}")
                    length, v, explicit = u_l(b, p + 8)[0], p + 12, raw_vr
                elif b"AA" <= raw_vr <= b"ZZ":
                    raise self.corrupt(p, f"{_tag_name(tag)} has VR {raw_vr.decode('latin-1')!r}, which is no "
                                          f"DICOM value representation")
                else:  # pydicom reads such an element as implicit VR (config.assume_implicit_vr_switch)
                    length, v = u_l(b, p + 4)[0], p + 8
            if tag in seen:
                raise self.corrupt(p, f"{_tag_name(tag)} appears twice in the same data set")
            seen.add(tag)
            last = tag
            if length == _UNDEFINED:
                if explicit is not None:
                    is_seq = explicit in (b"SQ", b"UN")  # pydicom: config.settings.infer_sq_for_un_vr
                else:
                    dvr = self._dict_vr(tag)
                    if dvr is None:  # private or unknown tag: a sequence when an item follows (as pydicom)
                        is_seq = v + 4 <= lim and (u_tag(b, v)[0] << 16 | u_tag(b, v)[1]) == _ITEM
                    else:
                        is_seq = dvr == "SQ"
                if is_seq:
                    p = self.sequence(v, end, None, _tag_name(tag), implicit=implicit, le=le, depth=depth + 1)
                else:
                    p = self.undefined_value(v, end, _tag_name(tag), le=le)
                continue
            q = v + length
            if explicit == b"SQ" or (explicit is None and self._dict_vr(tag) == "SQ"):
                name = _tag_name(tag)
                if q > end and end != _NO_END:
                    raise self.corrupt(p, f"{name} declares {length} bytes, to byte {q}, past the end of its "
                                          f"container at byte {end}")
                p = self.sequence(v, q, length, name, implicit=implicit, le=le, depth=depth + 1)
            else:
                if q > lim:
                    self.need(q, end, p, _tag_name(tag), f", which declares {length} bytes from byte {v}")
                if tag == 0x00020010 and stop_group == 2:  # TransferSyntaxUID of the file meta information
                    self.ts = b[v:q].decode("latin-1").strip("\0 ")
                p = q
            if kind == "top":
                self.top_count += 1

    def sequence(self, p: int, end: int, length: int | None, name: str, *, implicit: bool, le: bool,
                 depth: int) -> int:
        """Walk the items of a sequence (``length`` None: undefined, ``end`` is the outer bound)."""
        if depth > _MAX_DEPTH:
            raise self.corrupt(p, f"sequences nested deeper than {_MAX_DEPTH} levels", name)
        b, n = self.b, self.n
        u = struct.Struct(("<" if le else ">") + "HHL").unpack_from
        self.ctx.append(name)
        k = 0
        while True:
            if length is not None and p == end:
                break
            if p >= n:
                raise self.truncated(None, ", which has no sequence delimiter (FFFE,E0DD)" if length is None
                                     else f", which declares {length} bytes, up to byte {end}")
            if p == end:
                raise self.corrupt(p, f"no sequence delimiter (FFFE,E0DD) before the end of the enclosing element "
                                      f"at byte {end}")
            if p + 8 > min(n, end):
                self.need(p + 8, end, p, f"the header of item {k + 1}")
            g, el, ilen = u(b, p)
            tag = g << 16 | el
            if tag == _SEQ_END:
                if length is not None and p + 8 != end:
                    raise self.corrupt(p, f"a sequence delimiter inside a sequence of defined length (it ends at "
                                          f"byte {end})")
                p += 8
                break
            if tag != _ITEM:
                raise self.corrupt(p, f"({g:04X},{el:04X}) where item {k + 1} (FFFE,E000) or the sequence delimiter "
                                      f"(FFFE,E0DD) was expected")
            k += 1
            self.ctx.append(f"item {k}")
            imp = implicit or self.looks_implicit(p + 8, False)
            if ilen == _UNDEFINED:
                p, _ = self.dataset(p + 8, end, implicit=imp, le=le, kind="undefined", depth=depth)
            else:
                q = p + 8 + ilen
                if q > end and end != _NO_END:
                    raise self.corrupt(p, f"item {k} declares {ilen} bytes, to byte {q}, past the end of the "
                                          f"sequence at byte {end}")
                p, _ = self.dataset(p + 8, q, implicit=imp, le=le, kind="defined", depth=depth)
            self.ctx.pop()
        self.ctx.pop()
        return p

    def undefined_value(self, p: int, end: int, name: str, *, le: bool) -> int:
        """An undefined-length value that is no sequence (encapsulated pixel data): fragments, then the
        sequence delimiter; else, as pydicom does, the next sequence delimiter anywhere."""
        b, n = self.b, self.n
        u = struct.Struct(("<" if le else ">") + "HHL").unpack_from
        q = p
        while q + 8 <= min(n, end):
            g, el, flen = u(b, q)
            tag = g << 16 | el
            if tag == _SEQ_END:
                return q + 8
            if tag != _ITEM or q + 8 + flen > min(n, end):
                break
            q += 8 + flen
        delim = struct.pack(("<" if le else ">") + "HH", 0xFFFE, 0xE0DD)
        i = b.find(delim, p, min(n, end))
        if i < 0 or i + 8 > min(n, end):
            if end <= n:
                raise self.corrupt(p, f"{name} has no sequence delimiter (FFFE,E0DD) before the end of its "
                                      f"container at byte {end}")
            raise self.truncated(name, ", which has no sequence delimiter (FFFE,E0DD)")
        return i + 8


def check_dicom_bytes(data: bytes, path="<bytes>") -> DicomLayout:
    """Check that DICOM file bytes hold complete data elements, to the end of every sequence.

    Every element's declared length must fit inside the file and inside the sequence item that holds
    it, every undefined-length sequence and item must end with its delimiter, items of defined length
    must be filled exactly, and VRs must be DICOM VRs. The file is split into elements the way pydicom
    splits it (preamble optional, file meta explicit VR little endian, then the transfer syntax, with
    pydicom's implicit/explicit VR guesses), so every file this accepts reads completely.

    Raises
    ------
    ContourError
        ``"truncated or corrupt DICOM file: PATH (ends at byte N inside ContourData (3006,0050) of item 2
        of ContourSequence (3006,0040) of item 1 of ROIContourSequence (3006,0039) ...)"`` when the
        file ends inside an element, item or sequence, or ``"... (at byte N inside ...: what is wrong)"``
        when a length or VR is inconsistent.
    """
    b = data
    n = len(b)
    w = _Walk(b, path)
    if n == 0:
        raise ContourError(f"truncated or corrupt DICOM file: {path} (ends at byte 0: the file is empty); copy or "
                           f"export it again")
    p = 0
    if n >= 132 and b[128:132] == b"DICM":
        p = 132
        if n == 132:
            raise ContourError(f"truncated or corrupt DICOM file: {path} (ends at byte 132, right after the 'DICM' "
                               f"prefix: no data elements); copy or export it again")
    elif not any(b[:min(n, 128)]):  # a zero preamble (as most writers use) without the 'DICM' prefix after it
        if n < 132:
            raise ContourError(f"{path}: not a readable DICOM file (ends at byte {n} inside the 128-byte preamble "
                               f"and 'DICM' prefix, all zero bytes: truncated, or no DICOM file)")
        raise ContourError(f"{path}: not a readable DICOM file (a zero 128-byte preamble without the 'DICM' prefix "
                           f"after it: corrupt, or no DICOM file)")
    # file meta information: group 0002, explicit VR little endian (pydicom switches to implicit on a non-VR)
    ts = None
    meta = p + 4 <= n and struct.unpack_from("<H", b, p)[0] == 2
    if meta:
        w.ctx.append("the file meta information")
        p, _ = w.dataset(p, _NO_END, implicit=w.looks_implicit(p, False), le=True, kind="top", stop_group=2)
        w.ctx.pop()
        ts = w.ts
        if p >= n:
            raise ContourError(f"truncated or corrupt DICOM file: {path} (ends at byte {n} after the file meta "
                               f"information, before the data set); copy or export it again")
    if p + 4 <= n and struct.unpack_from("<H", b, p)[0] == 0:  # a command set (group 0000), implicit VR
        p, _ = w.dataset(p, _NO_END, implicit=True, le=True, kind="top", stop_group=0)
    implicit, le = True, True
    if p >= n:
        pass
    elif ts is None:  # pydicom's guess: explicit when the first VR is one; big endian by the group
        if p + 6 <= n and bytes(b[p + 4:p + 6]) in (_VR32 | _VR16):
            implicit = False
            le = struct.unpack_from("<H", b, p)[0] < 1024
    elif ts == _TS_IMPLICIT:
        pass
    elif ts == _TS_EXPLICIT_BE:
        implicit, le = False, False
    elif ts == _TS_DEFLATED:
        import zlib

        d = zlib.decompressobj(-zlib.MAX_WBITS)
        try:
            inflated = d.decompress(bytes(b[p:]))
        except zlib.error as e:
            raise ContourError(f"truncated or corrupt DICOM file: {path} (at byte {p}: the deflated data set does "
                               f"not inflate: {e}); copy or export it again") from None
        if not d.eof:
            raise ContourError(f"truncated or corrupt DICOM file: {path} (ends at byte {n} inside the deflated data "
                               f"set, which is cut short); copy or export it again")
        w = _Walk(inflated, path, note=f" of the data set inflated from byte {p}")
        b, n, p = inflated, len(inflated), 0
        implicit = False
    else:  # every other transfer syntax is explicit VR little endian (PS3.5 A.4)
        implicit = False
    if p < n:
        implicit = w.looks_implicit(p, implicit)
    try:
        _, last = w.dataset(p, _NO_END, implicit=implicit, le=le, kind="top")
    except ContourError:
        if p == 0 and w.top_count == 0:  # no preamble, no file meta, and not one element: no DICOM at all
            raise ContourError(f"{path}: not a readable DICOM file (no 'DICM' prefix at byte 128, and its first "
                               f"bytes are no complete DICOM data element); give a DICOM file") from None
        raise
    return DicomLayout(len(data), last)
