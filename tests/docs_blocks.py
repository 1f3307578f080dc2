"""The docs' code blocks, read from the page they live on, so the tests run what the docs show."""
from __future__ import annotations

import re
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def doc_block(page: str, marker: str) -> str:
    """The python block right after ``<!-- marker -->`` on ``docs/<page>``; a lost marker fails naming both."""
    text = (DOCS / page).read_text()
    block = re.search(rf"<!-- {re.escape(marker)} -->\s*```python\n(.*?)```", text, re.S)
    assert block is not None, f"docs/{page} lost its <!-- {marker} --> block"
    return block.group(1)
