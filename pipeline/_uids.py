"""The study's UIDs: the series' own where its headers carry valid ones, content-derived substitutes where not.

Anonymised series routinely lose or empty StudyInstanceUID, SeriesInstanceUID,
FrameOfReferenceUID and SOPInstanceUID. An export that must carry a UID (the
DICOM SR) then uses a substitute derived from the DICOM files' contents (the
same files give the same UID: ``2.25.`` and a name-based UUID, as PS3.5 B.2 allows);
the manifest records which ones were derived. ``candidates.json`` and the
results database carry only the series' real UIDs, or null.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["StudyUIDs", "derived_uid", "is_valid_uid"]

_KEYWORDS = ("StudyInstanceUID", "SeriesInstanceUID", "FrameOfReferenceUID")  # in the order of the fields
_UID = re.compile(r"(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*")


def is_valid_uid(value) -> bool:
    """True for a DICOM UID: dot-separated numbers without leading zeros, at most 64 characters."""
    return isinstance(value, str) and 0 < len(value) <= 64 and _UID.fullmatch(value) is not None


def derived_uid(content_sha256: str, what: str) -> str:
    """A UID derived from the input's content hash and what it stands for (``2.25.`` + 128 bits)."""
    import uuid

    # A name-based (version 5) UUID as a 2.25 UID: the same content and purpose, the same UID.
    # (pydicom's generate_uid ignores its entropy for the 2.25 root and would give a random one.)
    name = f"latticecad substitute UID/{content_sha256}/{what}"
    return f"2.25.{uuid.uuid5(uuid.NAMESPACE_OID, name).int}"


@dataclass(frozen=True)
class StudyUIDs:
    """The UIDs a study's exports use.

    Attributes
    ----------
    study, series, frame_of_reference : str
        Always valid UIDs: the header's, or a content-derived substitute.
    derived : tuple of str
        The DICOM keywords whose value is a substitute (``"StudyInstanceUID"``, ...).
    """

    study: str
    series: str
    frame_of_reference: str
    derived: tuple[str, ...] = ()

    @classmethod
    def from_headers(cls, study: str, series: str, frame_of_reference: str, content_sha256: str) -> "StudyUIDs":
        """Keep each valid header UID; substitute the missing, empty or malformed ones."""
        values, derived = [], []
        for keyword, value in zip(_KEYWORDS, (study, series, frame_of_reference), strict=True):
            if is_valid_uid(value):
                values.append(value)
            else:
                values.append(derived_uid(content_sha256, keyword))
                derived.append(keyword)
        return cls(*values, derived=tuple(derived))

    def real(self, keyword: str) -> str | None:
        """The header's own value of ``keyword``, or None where it was substituted."""
        value = dict(zip(_KEYWORDS, (self.study, self.series, self.frame_of_reference), strict=True))[keyword]
        return None if keyword in self.derived else value

    @classmethod
    def from_dict(cls, doc: dict) -> "StudyUIDs":
        """Read back :meth:`to_dict` (a manifest's ``uids``)."""
        value = {k: (doc.get(k) or {}).get("value", "") for k in _KEYWORDS}
        derived = tuple(k for k in _KEYWORDS if (doc.get(k) or {}).get("source") != "header")
        return cls(*(value[k] for k in _KEYWORDS), derived=derived)

    def to_dict(self) -> dict:
        """For the manifest: each UID with where it came from."""
        return {
            keyword: {"value": value, "source": "derived from the DICOM files' contents" if keyword in self.derived
                      else "header"}  # fmt: skip
            for keyword, value in zip(_KEYWORDS, (self.study, self.series, self.frame_of_reference), strict=True)
        }
