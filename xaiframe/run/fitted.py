"""What a run keeps of each fitted explainer: its parameters and extras as JSON, its fitted state in ``fitted/``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

from xaiframe.core.explainer import Explainer
from xaiframe.core.explanation import jsonable
from xaiframe.core.validation import error_text


def safe_extras(explainer: Explainer) -> dict[str, Any]:
    """``summary_extras()`` if it is a dict JSON can hold, else ``{"summary_error": why}``."""
    try:
        extras = explainer.summary_extras()
    except Exception as exc:  # noqa: BLE001 - a failing plugin must not stop the comparison
        return {"summary_error": error_text(exc)}
    if not isinstance(extras, Mapping):
        return {"summary_error": f"summary_extras returned {type(extras).__name__}, not a dict"}
    try:
        json.dumps(jsonable(dict(extras)), allow_nan=True)
    except (TypeError, ValueError) as exc:
        return {"summary_error": f"summary_extras cannot be written as JSON: {exc}"}
    return dict(extras)


def params_json(explainer: Any) -> dict[str, Any]:
    """An explainer's parameters for ``run.json``: each as its JSON value when JSON can hold it (numbers, strings,
    lists, dicts, None), else as its ``repr`` (a constraint object, a path object)."""
    out: dict[str, Any] = {}
    for k, v in explainer.get_params().items():
        try:
            value = jsonable(v)
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError):
            value = repr(v)
        out[k] = value if not isinstance(v, Path) else str(v)
    return out


def relative_to_run(value: Any, root: Path) -> Any:
    """``value`` with every str/Path inside the run folder made relative to it (POSIX form); recursive."""
    if isinstance(value, Mapping):
        return {k: relative_to_run(v, root) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [relative_to_run(v, root) for v in value]
    if isinstance(value, (str, Path)) and str(value):
        p = Path(value)
        looks_like_path = isinstance(value, Path) or p.is_absolute() or "/" in str(value) or p.exists()
        if looks_like_path:
            try:
                resolved = p.resolve()
            except (OSError, RuntimeError):
                return str(value)
            if resolved == root or root in resolved.parents:
                return resolved.relative_to(root).as_posix()
        return str(value)
    return value


def save_fitted(explainer: Explainer, name: str, out: Path, entry: dict[str, Any], say) -> None:
    """Call ``explainer.save_fitted(out/fitted/name)`` if it has one; store its params as ``reload_params``."""
    save = getattr(explainer, "save_fitted", None)
    if not callable(save):
        return
    folder = out / "fitted"
    try:
        folder.mkdir(exist_ok=True)
        params = save(folder / name)
        if params is not None:
            if not isinstance(params, Mapping):
                raise TypeError(f"save_fitted returned {type(params).__name__}, not a dict or None")
            params = relative_to_run(dict(params), out.resolve())
            json.dumps(jsonable(params), allow_nan=False)
            entry["reload_params"] = params
    except Exception as exc:  # noqa: BLE001 - saving is a convenience; the run goes on without it
        entry["save_fitted_error"] = error_text(exc)
        say(f"  warning: {name}: its fitted state could not be saved: {entry['save_fitted_error']}")
    finally:
        try:
            folder.rmdir()  # only succeeds when nothing was saved
        except OSError:
            pass
