# Source me (bash): `source scripts/env.sh`. Sets up and activates the project environment.
#
# Idempotent: creates the virtual environment on first use and reuses it afterwards; installs
# the pinned requirements only when they changed (a sha256 stamp in the venv) and re-runs
# `pip install -e .` only when setup.py / setup.cfg / package.xml changed.
#
# Switch:   ORASIS_ROS_DISTRO=jazzy (default) -> .venv          requirements/ros-jazzy.txt
#           ORASIS_ROS_DISTRO=kilted          -> .venv-kilted   requirements/ros-kilted.txt
# Optional: ORASIS_PYTHON=/path/to/python3.11 (interpreter used to create the venv),
#           ORASIS_VENV=/path (venv location), ROS_DOMAIN_ID (kept when already set).
# Exports:  VIRTUAL_ENV, PATH, AMENT_PREFIX_PATH=$VIRTUAL_ENV, ORASIS_DATA (when found, see
#           _orasis_find_data; kept when already set),
#           ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_DOMAIN_ID, ORASIS_ROOT,
#           ORASIS_ROS_DISTRO.

_orasis_fail() {
    echo "orasis env: $*" >&2
    return 1
}

_orasis_is_py311() {
    [ -n "$1" ] && "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' \
        >/dev/null 2>&1
}

_orasis_find_python() {
    # The ROS 2 wheels on the package index are built for CPython 3.11 (cp311) only.
    local cand
    for cand in "${ORASIS_PYTHON:-}" python3.11 python3 python; do
        [ -n "$cand" ] || continue
        cand="$(command -v "$cand" 2>/dev/null)" || continue
        if _orasis_is_py311 "$cand"; then
            echo "$cand"
            return 0
        fi
    done
    return 1
}

_orasis_pip() {
    # pip, minus the harmless per-package warnings about this machine's missing local indexes.
    # Safe under `set -e` in the caller: no failing pipeline, pip's own status is returned.
    local out rc=0
    out="$("$VIRTUAL_ENV_PIP" -m pip "$@" 2>&1)" || rc=$?
    if [ -n "$out" ]; then
        printf '%s\n' "$out" | grep -v "^WARNING: Location 'file:.*is ignored" >&2 || true
    fi
    return "$rc"
}

_orasis_hash() {
    cat "$@" | sha256sum | cut -d' ' -f1
}

# Hold an flock on /tmp/orasis-ros-domains/<id>.lock for the life of this shell (and of the
# processes it starts): the test harness (test/ros_harness.py) uses the same lock files, so
# concurrent runs never share a domain. 60-69 belong to the coordinator's ad-hoc runs; 10-59 to
# the helpers' ad-hoc runs, so those come last.
_orasis_pick_domain() {
    local dir=/tmp/orasis-ros-domains id fd
    mkdir -p "$dir" 2>/dev/null && chmod 1777 "$dir" 2>/dev/null
    for id in $(seq 70 101) $(seq 0 9) $(seq 10 59); do
        exec {fd}>>"$dir/$id.lock" || continue
        if flock -n "$fd"; then
            ORASIS_DOMAIN_LOCK_FD=$fd
            ROS_DOMAIN_ID=$id
            return 0
        fi
        exec {fd}>&-
    done
    return 1
}

# The evaluation data (MRCLAM, pose graphs) lives in shared/data beside the repository: beside
# this checkout, or beside the repository it was cloned from (a clean clone made elsewhere).
_orasis_find_data() {
    local dir
    for dir in "$1" "$(git -C "$1" config --get remote.origin.url 2>/dev/null)"; do
        dir="${dir#file://}"
        [ -n "$dir" ] && [ -d "$dir" ] || continue
        dir="$(cd "$dir" && pwd)"
        while [ "$dir" != "/" ]; do
            dir="$(dirname "$dir")"
            if [ -d "$dir/shared/data/mrclam" ]; then
                echo "$dir/shared/data"
                return 0
            fi
        done
    done
    return 1
}

_orasis_setup() {
    local root distro venv py reqs req_hash pkg_hash
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
    distro="${ORASIS_ROS_DISTRO:-jazzy}"
    case "$distro" in
        jazzy) venv="${ORASIS_VENV:-$root/.venv}" ;;
        kilted) venv="${ORASIS_VENV:-$root/.venv-kilted}" ;;
        *) _orasis_fail "ORASIS_ROS_DISTRO must be 'jazzy' or 'kilted', not '$distro'"; return 1 ;;
    esac
    reqs="$root/requirements/ros-$distro.txt"

    if ! _orasis_is_py311 "$venv/bin/python"; then
        if [ -e "$venv" ]; then
            _orasis_fail "$venv exists but its python is not CPython 3.11; remove it and retry"
            return 1
        fi
        if ! py="$(_orasis_find_python)"; then
            _orasis_fail "need CPython 3.11 (the ROS 2 $distro wheels are cp311 only)." \
                "Install it (Debian 12: apt-get install python3.11 python3.11-venv) or set" \
                "ORASIS_PYTHON=/path/to/python3.11."
            return 1
        fi
        echo "orasis env: creating $venv with $py" >&2
        if ! "$py" -c 'import ensurepip' >/dev/null 2>&1 && [ "$(id -u)" = 0 ] &&
            command -v apt-get >/dev/null 2>&1; then
            # Fresh Debian/Ubuntu: python3.11 is there, its venv module is a separate package.
            echo "orasis env: apt-get install -y python3.11-venv (ensurepip is missing)" >&2
            apt-get install -y -q python3.11-venv >&2 ||
                { apt-get update -q >&2 && apt-get install -y -q python3.11-venv >&2; }
        fi
        if ! "$py" -m venv "$venv"; then
            rm -rf "$venv"
            _orasis_fail "'$py -m venv' failed (Debian/Ubuntu: apt-get install python3.11-venv)"
            return 1
        fi
    fi
    # colcon must never crawl into the venv (it holds ROS package.xml files of its own).
    [ -e "$venv/COLCON_IGNORE" ] || : >"$venv/COLCON_IGNORE"

    req_hash="$(_orasis_hash "$reqs" "$root/requirements/dev.txt" "$root/requirements/plot.txt")" || return 1
    if [ "$(cat "$venv/.orasis-requirements.sha256" 2>/dev/null)" != "$req_hash" ]; then
        echo "orasis env: installing requirements/ros-$distro.txt into $venv" >&2
        VIRTUAL_ENV_PIP="$venv/bin/python" _orasis_pip install --quiet -r "$reqs" ||
            { _orasis_fail "pip install -r $reqs failed"; return 1; }
        echo "$req_hash" >"$venv/.orasis-requirements.sha256"
        rm -f "$venv/.orasis-editable.sha256"
    fi

    pkg_hash="$(_orasis_hash "$root/setup.py" "$root/setup.cfg" "$root/package.xml")" || return 1
    pkg_hash="$pkg_hash:$root"
    if [ "$(cat "$venv/.orasis-editable.sha256" 2>/dev/null)" != "$pkg_hash" ] ||
        [ ! -x "$venv/bin/estimator" ]; then
        echo "orasis env: pip install -e $root" >&2
        # --no-build-isolation: build with the pinned setuptools, no download of the newest.
        VIRTUAL_ENV_PIP="$venv/bin/python" _orasis_pip install --quiet --no-deps \
            --no-build-isolation -e "$root" ||
            { _orasis_fail "pip install -e $root failed"; return 1; }
        echo "$pkg_hash" >"$venv/.orasis-editable.sha256"
    fi

    export ORASIS_ROOT="$root" ORASIS_ROS_DISTRO="$distro" VIRTUAL_ENV="$venv"
    if [ -z "${ORASIS_DATA:-}" ]; then
        local data
        data="$(_orasis_find_data "$root")" && export ORASIS_DATA="$data"
    fi
    case ":$PATH:" in
        *":$venv/bin:"*) ;;
        *) export PATH="$venv/bin:$PATH" ;;
    esac
    export AMENT_PREFIX_PATH="$venv"
    export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
    unset ROS_LOCALHOST_ONLY PYTHONHOME
    if [ -z "${ROS_DOMAIN_ID:-}" ]; then
        # Not in $(...): the lock's file descriptor must stay open in this shell.
        _orasis_pick_domain || { _orasis_fail "no free ROS_DOMAIN_ID"; return 1; }
        export ROS_DOMAIN_ID
    fi
    return 0
}

_orasis_setup
