"""The check of a run folder's result.json shared by the command tests (a helper module, not a test file)."""
import json

from optim.result import RunResult


def read_run_result(folder) -> RunResult:
    """``folder``'s result.json as the one run record; a key that is not one of its fields, or a
    field it lacks, fails the test."""
    record = json.loads((folder / "result.json").read_text())
    fields = set(RunResult.__dataclass_fields__)
    assert set(record) == fields, sorted(set(record) ^ fields)
    return RunResult.from_dict(record)
