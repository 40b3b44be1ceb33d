"""Checks OpenSCENARIO files with the format's own tools and prints what they read.

For every .xosc file given: validates it against the OpenSCENARIO 1.2 XSD that ASAM's
Quality Checker bundle ships (PyPI `asam-qc-openscenarioxml`, with `xmlschema`), runs the
bundle's OpenSCENARIO checks (XML, schema, references, parameters, data types) and reads every
trajectory back with lxml. Prints one JSON object: per file, the schema errors, each checker's
status and issues, and the trajectories' vertices as [time, x, y, h]. Exits 1 when any file
fails a check, so the output says which and why.
"""

import json
import os
import sys

import qc_openscenario
import xmlschema
from lxml import etree
from qc_baselib import Configuration, Result, StatusType
from qc_openscenario import constants
from qc_openscenario.main import run_checks

SCHEMA_CHECKER = "check_asam_xosc_xml_valid_schema"
SCHEMA = os.path.join(
    os.path.dirname(qc_openscenario.__file__), "schema", "1.2.0", "OpenSCENARIO.xsd"
)


def quality_checks(path):
    config = Configuration()
    config.set_config_param("InputFile", path)
    config.register_checker_bundle(constants.BUNDLE_NAME)
    result = Result()
    result.register_checker_bundle(
        name=constants.BUNDLE_NAME,
        description="OpenScenario checker bundle",
        version=constants.BUNDLE_VERSION,
        summary="",
    )
    run_checks(config, result)
    checkers = {}
    for checker in result.get_checker_results(constants.BUNDLE_NAME):
        issues = [
            {"rule": i.rule_uid, "level": str(i.level), "description": i.description}
            for i in checker.issues
        ]
        checkers[checker.checker_id] = {
            "status": str(checker.status.value if checker.status else None),
            "summary": checker.summary,
            "issues": issues,
        }
    return checkers


def trajectories(path):
    tree = etree.parse(path)
    out = {}
    for t in tree.iter("Trajectory"):
        out[t.get("name")] = [
            [float(v.get("time"))]
            + [float(w.get(k)) for k in ("x", "y", "h")]
            for v in t.iter("Vertex")
            for w in v.iter("WorldPosition")
        ]
    return out


def main(paths):
    schema = xmlschema.XMLSchema(SCHEMA)
    report, failed = {}, False
    for path in paths:
        errors = [str(e.reason) for e in schema.iter_errors(path)][:10]
        checkers = quality_checks(path)
        bad = [
            name
            for name, c in checkers.items()
            if c["issues"] or c["status"] not in ("completed", "skipped")
        ]
        # The schema check must have run (it is skipped when the version cannot be read).
        if checkers.get(SCHEMA_CHECKER, {}).get("status") != "completed":
            bad.append(SCHEMA_CHECKER + " did not complete")
        failed |= bool(errors or bad)
        report[path] = {
            "schema_errors": errors,
            "checkers": checkers,
            "failed_checkers": bad,
            "trajectories": trajectories(path),
        }
    json.dump(report, sys.stdout)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
