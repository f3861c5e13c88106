"""MkDocs hook: put pages that other parts of the project write into the nav once they exist.

``docs/layers.md`` (the layer catalogue with shapes and parameter counts) is written by the
network-layers work; listing it in ``mkdocs.yml`` before it exists would make the strict build
fail, so it is inserted here, after "Architecture", only when the file is present.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

OPTIONAL_PAGES = [("Layers: shapes and parameters", "layers.md", "Architecture")]


def on_config(config: Any, **kwargs: Any) -> Any:
    docs = Path(config["docs_dir"])
    nav = config.get("nav") or []
    listed = {next(iter(item.values())) for item in nav if isinstance(item, dict)}
    for title, page, after in OPTIONAL_PAGES:
        if page in listed or not (docs / page).exists():
            continue
        index = next(
            (i + 1 for i, item in enumerate(nav) if isinstance(item, dict) and after in item),
            len(nav),
        )
        nav.insert(index, {title: page})
    config["nav"] = nav
    return config
