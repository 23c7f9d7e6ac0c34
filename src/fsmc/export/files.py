"""The text of every file an export writes, from what it is made of (one place: the export
writes it, the verification checks that the folder still holds it)."""

from __future__ import annotations

import re

from fsmc.export import c_code, harness


def clean_source(text: str) -> str:
    """``text`` fit for a C comment: one line, printable, no comment terminator."""
    text = re.sub(r"[\x00-\x1f\x7f]", " ", str(text))
    return text.replace("*/", "* /").replace("/*", "/ *")


def render(plant, gains, controller, dt: float, *, force_loop: bool, f_ref, float32: bool,
           source: str) -> dict[str, str]:
    """``{file name: text}`` of the controller's header and source, the replay program and
    the Makefile."""
    k = c_code.constants(plant, gains, controller, dt, force_loop=force_loop, f_ref=f_ref,
                         float32=float32)
    source = clean_source(source)
    return {
        c_code.HEADER: c_code.header_text(k, gains, source),
        c_code.SOURCE: c_code.source_text(k, gains, source),
        harness.REPLAY: harness.replay_text(k),
        harness.MAKEFILE: harness.makefile_text(),
    }
