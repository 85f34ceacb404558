#!/usr/bin/env bash
# Create and bring up virtual CAN (vcan) interfaces for candiag's SocketCAN
# tests and demo, or remove them again. Idempotent: an interface that is
# already there is only brought up; one that is already gone is left alone.
#
# Exit codes:
#   0  done
#   2  usage error (unknown option, bad interface name)
#   3  not root: no CAP_NET_ADMIN
#   4  `ip` (iproute2) is not installed
#   5  the kernel has no vcan support (CONFIG_CAN_VCAN) and no module loads
#   6  `ip` failed otherwise, or NAME exists and is not a vcan interface
set -euo pipefail

readonly PROG=vcan_setup.sh
readonly CAP_NET_ADMIN=12

usage() {
    cat <<EOF
usage: $PROG [NAME...]          create (if missing) and bring up vcan interfaces
       $PROG --down [NAME...]   remove them
       $PROG -h | --help

NAME defaults to vcan0. Needs root (CAP_NET_ADMIN) and iproute2; loads the
vcan module with modprobe when the kernel does not know the vcan type yet.

Exit codes: 0 done, 2 usage, 3 not root, 4 no ip command, 5 no vcan support
in the kernel, 6 ip failed or NAME is not a vcan interface.
EOF
}

die() {  # die CODE MESSAGE...
    local code=$1
    shift
    printf '%s: %s\n' "$PROG" "$*" >&2
    exit "$code"
}

has_net_admin() {
    [[ $EUID -eq 0 ]] && return 0
    local key value
    while read -r key value _; do
        if [[ $key == CapEff: ]]; then
            (( (16#$value >> CAP_NET_ADMIN) & 1 )) && return 0
            return 1
        fi
    done </proc/self/status
    return 1
}

# The link kind of NAME ("vcan", "can", "" for none reported); fails when
# NAME does not exist.
link_kind() {
    local out
    out=$(ip -details -oneline link show dev "$1" 2>/dev/null) || return 1
    if [[ $out =~ [[:space:]]vcan[[:space:]] ]]; then
        printf 'vcan\n'
    else
        printf 'other\n'
    fi
}

no_vcan() {  # no_vcan NAME IP_ERROR MODPROBE_OUTCOME
    local release
    release=$(uname -r 2>/dev/null || printf 'unknown')
    {
        printf '%s: no vcan support in this kernel (%s): ' "$PROG" "$release"
        printf "'ip link add dev %s type vcan' says \"%s\", and %s.\n" "$1" "$2" "$3"
        printf '  Ways out: boot a kernel built with CONFIG_CAN_VCAN (=y, or =m and then\n'
        printf "  'modprobe vcan'); run the SocketCAN tests in the project's VM runner (a kernel\n"
        printf "  with vcan under qemu); or, with no SocketCAN at all, use python-can's\n"
        printf '  udp_multicast interface inside a private network namespace (unshare --net).\n'
    } >&2
    exit 5
}

load_vcan_module() {  # prints what happened; succeeds when the module loaded
    local out release note=""
    release=$(uname -r 2>/dev/null || printf 'unknown')
    [[ -d /lib/modules/$release ]] || note="; there are no kernel modules (no /lib/modules/$release)"
    if ! command -v modprobe >/dev/null 2>&1; then
        printf 'modprobe is not installed (package kmod)%s' "$note"
        return 1
    fi
    if ! out=$(modprobe vcan 2>&1); then
        printf "'modprobe vcan' failed: %s%s" "${out:-no message}" "$note"
        return 1
    fi
    printf "'modprobe vcan' loaded the module"
}

create() {
    local name=$1 out kind outcome
    if kind=$(link_kind "$name"); then
        [[ $kind == vcan ]] || die 6 "$name exists and is not a vcan interface: leaving it alone"
        ip link set dev "$name" up || die 6 "could not bring $name up"
        printf 'up: %s (already existed)\n' "$name"
        return
    fi
    if ! out=$(ip link add dev "$name" type vcan 2>&1); then
        if [[ $out != *"Unknown device type"* && $out != *"not supported"* ]]; then
            die 6 "'ip link add dev $name type vcan' failed: $out"
        fi
        if ! outcome=$(load_vcan_module); then
            no_vcan "$name" "$out" "$outcome"
        fi
        out=$(ip link add dev "$name" type vcan 2>&1) || no_vcan "$name" "$out" "$outcome"
    fi
    ip link set dev "$name" up || die 6 "could not bring $name up"
    printf 'created: %s (up)\n' "$name"
}

remove() {
    local name=$1 kind
    if ! kind=$(link_kind "$name"); then
        printf 'absent: %s (nothing to remove)\n' "$name"
        return
    fi
    [[ $kind == vcan ]] || die 6 "$name is not a vcan interface: not removing it"
    ip link delete dev "$name" || die 6 "could not remove $name"
    printf 'removed: %s\n' "$name"
}

main() {
    local -a argv=("$@")
    local mode=up
    local -a names=()
    while (( $# > 0 )); do
        case $1 in
            -h|--help) usage; exit 0 ;;
            --down) mode=down ;;
            --) shift; names+=("$@"); break ;;
            -*) printf '%s: unknown option %s\n' "$PROG" "$1" >&2; usage >&2; exit 2 ;;
            *) names+=("$1") ;;
        esac
        shift
    done
    (( ${#names[@]} > 0 )) || names=(vcan0)
    local name
    for name in "${names[@]}"; do
        # Linux interface names: 1..15 bytes, no '/', ':' or whitespace.
        [[ $name =~ ^[A-Za-z0-9_.-]{1,15}$ ]] \
            || die 2 "bad interface name '$name' (1 to 15 of A-Z a-z 0-9 _ . -)"
    done
    local verb=create
    [[ $mode == up ]] || verb=remove
    if ! has_net_admin; then
        die 3 "must run as root (CAP_NET_ADMIN) to $verb ${names[*]}: try sudo $0${argv[*]:+ ${argv[*]}}"
    fi
    command -v ip >/dev/null 2>&1 \
        || die 4 "the 'ip' command is missing: install iproute2 (apt-get install iproute2)"
    for name in "${names[@]}"; do
        if [[ $mode == up ]]; then create "$name"; else remove "$name"; fi
    done
}

main "$@"
