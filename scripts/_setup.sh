# Shared set-up for scripts/demo and scripts/test (sourced, not run).
# Creates .venv when missing, installs the package, and checks that headless
# rendering (Mesa EGL) is available.
set -euo pipefail

UVS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
UVS_VENV="${UVS_VENV:-$UVS_ROOT/.venv}"

uvs_pick_python() {
    # drake needs CPython 3.11 or newer. UVS_PYTHON, when set, is used or refused (never
    # silently replaced by another interpreter); otherwise take the first one found.
    local candidate
    if [ -n "${UVS_PYTHON:-}" ]; then
        if ! "$UVS_PYTHON" -c 'import sys' >/dev/null 2>&1; then
            echo "uvs: UVS_PYTHON=$UVS_PYTHON does not run (not found, or a shim of an inactive version)" >&2
            return 1
        fi
        if ! "$UVS_PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
            echo "uvs: UVS_PYTHON=$UVS_PYTHON is Python $("$UVS_PYTHON" -c 'import platform; print(platform.python_version())'); drake needs 3.11 or newer" >&2
            return 1
        fi
        echo "$UVS_PYTHON"
        return 0
    fi
    for candidate in python3 python3.12 python3.11 python3.13; do
        [ -n "$candidate" ] || continue
        command -v "$candidate" >/dev/null 2>&1 || continue
        if "$candidate" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
            echo "$candidate"
            return 0
        fi
    done
    echo "uvs: no Python >= 3.11 found (set UVS_PYTHON to one)" >&2
    return 1
}

uvs_check_egl() {
    # RenderEngineVtk renders headless through Mesa EGL.
    local missing=() libs
    # Read ldconfig's list once: piped into grep -q, ldconfig could die of SIGPIPE once its
    # output outgrew the pipe, and under pipefail that would read as "missing".
    libs="$(ldconfig -p 2>/dev/null || true)"
    grep -q 'libEGL.so.1' <<<"$libs" || missing+=(libegl1)
    grep -q 'libEGL_mesa.so.0' <<<"$libs" || missing+=(libegl-mesa0)
    # Mesa's software rasterizer: swrast_dri.so (Mesa < 24) or libdril_dri.so (Mesa >= 24),
    # under a multiarch folder or /usr/lib/dri. (One ls of all the paths fails when any is
    # absent, which made every set-up reinstall the package.)
    local dri found=0
    for dri in /usr/lib/*/dri/swrast_dri.so /usr/lib/dri/swrast_dri.so /usr/lib/*/dri/libdril_dri.so \
        /usr/lib/dri/libdril_dri.so; do
        [ -e "$dri" ] && found=1 && break
    done
    [ "$found" = 1 ] || missing+=(libgl1-mesa-dri)
    [ ${#missing[@]} -eq 0 ] && return 0
    local cmd="apt-get update && apt-get install -y --no-install-recommends ${missing[*]}"
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "uvs: installing Mesa EGL for headless rendering: ${missing[*]}" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
    else
        echo "uvs: headless rendering needs Mesa EGL (${missing[*]}). Install it with:" >&2
        echo "    sudo sh -c '$cmd'" >&2
        return 1
    fi
}

uvs_ensure_venv() {
    # $1: pip extras, e.g. "[test]" or "".
    local extras="${1:-}"
    if [ ! -x "$UVS_VENV/bin/python" ]; then
        local py
        py="$(uvs_pick_python)"
        echo "uvs: creating $UVS_VENV with $("$py" --version 2>&1)" >&2
        "$py" -m venv "$UVS_VENV"
    fi
    # Reinstall only when the package metadata or the requested extras change.
    local stamp="$UVS_VENV/.uvs-installed"
    local want
    want="$(cat "$UVS_ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1)${extras}"
    if [ ! -f "$stamp" ] || ! grep -qxF "$want" "$stamp" ; then
        echo "uvs: installing uvs$extras into $UVS_VENV" >&2
        # The venv's own pip will do when it is 23 or newer (Python 3.11's is 23.2); upgrading
        # it costs a fresh set-up ~2 s.
        if ! "$UVS_VENV/bin/python" -c 'import sys, pip; sys.exit(int(pip.__version__.split(".")[0]) < 23)' 2>/dev/null; then
            "$UVS_VENV/bin/python" -m pip install -q --upgrade pip >&2
        fi
        "$UVS_VENV/bin/python" -m pip install -q --no-compile -e "$UVS_ROOT$extras" >&2
        # Byte-compile on every core (pip compiles one file after another: two thirds of a
        # fresh set-up), leaving out what is never imported: the packages' own test suites
        # and MOSEK's 3.5 MB Python API (drake links the solver's library, not its Python).
        # A file left out is compiled when imported, as always.
        local site
        site="$("$UVS_VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
        "$UVS_VENV/bin/python" -m compileall -q -j 0 -x '/(tests?|mosek)/' "$site" >/dev/null ||
            echo "uvs: some files in $site did not byte-compile (they compile when imported)" >&2
        echo "$want" >> "$stamp"
    fi
}
