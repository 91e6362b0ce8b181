#!/bin/sh
# Run a lineslam module with the Python that has lineslam installed (sourced by the wrappers).
#
# Why: roslaunch starts node executables directly, but lineslam lives in a venv (made from
# Debian's python3 with --system-site-packages, so it sees rospy). The Python is, in order:
# $LINESLAM_PYTHON; the venv this package sits in (a pip install puts it in site-packages);
# the .venv of the source checkout this package sits in; /usr/bin/python3.
find_python() {
    if [ -n "${LINESLAM_PYTHON:-}" ]; then
        echo "$LINESLAM_PYTHON"
        return
    fi
    dir=$(cd "$(dirname "$0")" && pwd -P)
    while [ "$dir" != "/" ]; do
        if [ -f "$dir/pyvenv.cfg" ] && [ -x "$dir/bin/python" ]; then
            echo "$dir/bin/python"
            return
        fi
        if [ -x "$dir/.venv/bin/python" ] && [ -f "$dir/pyproject.toml" ]; then
            echo "$dir/.venv/bin/python"
            return
        fi
        dir=$(dirname "$dir")
    done
    echo /usr/bin/python3
}
