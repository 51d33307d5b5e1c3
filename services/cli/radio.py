"""``cdc radio``: inspect the radio model.

- ``cdc radio link --distance M [--nlos] [--bits B | --peers P] [--rbs M] [--json]``: the link
  budget and FBL loss of one packet at one distance (large-scale SNR: no shadowing, no fading;
  ``p_loss`` is the paper's formula, without the log term unless ``--log-term``).
- ``cdc radio map --map NAME [--out radio.png] [--json]``: the SNR field over a map with its
  obstacles and the AP (the paper's "Sample Radio Map"), and per-cell SNR / p_success.
"""
from __future__ import annotations

import argparse
import json
import sys

from services.radio import report
from services.radio.config import RadioConfig


def _add_radio_params(p: argparse.ArgumentParser) -> None:
    d = RadioConfig()
    g = p.add_argument_group("radio parameters")
    g.add_argument("--preset", default=d.preset, help="path-loss preset: inh-office | umi-street-canyon")
    g.add_argument("--f0-ghz", type=float, default=d.f0_ghz, help="carrier frequency in GHz (default %(default)s)")
    g.add_argument("--b-rb-hz", type=float, default=d.b_rb_hz, help="RB bandwidth in Hz (default %(default)g)")
    g.add_argument("--eta", type=float, default=d.eta, help="data share of the RB, in (0, 1] (default %(default)s)")
    g.add_argument("--t-slot-s", type=float, default=d.t_slot_s,
                   help="air time of a packet on one RB in s (the paper's T_pkt in n = eta B T; default %(default)g)")
    g.add_argument("--nf-db", type=float, default=d.nf_db, help="noise figure in dB (default %(default)s)")
    g.add_argument("--p-tx-dbm", type=float, default=None,
                   help=f"transmit power per RB in dBm (default: UL {d.p_tx_ul_dbm:g}, DL {d.p_tx_dl_dbm:g})")
    g.add_argument("--direction", choices=("ul", "dl"), default="ul", help="link direction (default ul)")
    g.add_argument("--log-term", action="store_true", help="include log2(n)/(2n) in the FBL approximation")
    g.add_argument("--target-reliability", type=float, default=d.target_reliability,
                   help="MCS / RB-demand target (default %(default)s)")


def _config(args, **extra) -> RadioConfig:
    kw = dict(preset=args.preset, f0_ghz=args.f0_ghz, b_rb_hz=args.b_rb_hz, eta=args.eta, t_slot_s=args.t_slot_s,
              nf_db=args.nf_db, log_term=bool(args.log_term), target_reliability=args.target_reliability)
    if args.p_tx_dbm is not None:
        kw["p_tx_ul_dbm" if args.direction == "ul" else "p_tx_dl_dbm"] = args.p_tx_dbm
    kw.update(extra)
    return RadioConfig(**kw)


def _packet_bits(args, cfg: RadioConfig) -> int:
    return report.packet_bits(cfg, args.direction, args.bits, args.peers)


def cmd_link(args) -> int:
    cfg = _config(args)
    rec = report.link_budget(args.distance, args.nlos, _packet_bits(args, cfg), report.check_rbs(args.rbs), cfg, args.direction)
    if args.json:
        print(json.dumps(rec))
    else:
        for k, v in rec.items():
            print(f"{k:>20}  {v}")
    return 0


def cmd_map(args) -> int:
    from services.mapf.maps import resolve_map
    from services.radio.snr_field import SnrField

    grid = resolve_map(args.map, args.maps_dir)
    cfg = _config(args, ap=report.parse_ap(args.ap), cell_size_m=args.cell_size_m, shadowing=not args.no_shadowing,
                  fading=not args.no_fading)
    field = SnrField(grid, cfg, args.seed)
    rec = report.radio_map_record(grid, field, _packet_bits(args, cfg), report.check_rbs(args.rbs), args.direction)
    out = args.out if (args.out or args.json) else "radio.png"
    if out:
        report.draw_radio_map(grid, field, rec, out)
        if not args.json:
            s = rec["summary"]
            print(f"wrote {out}: {grid.name}, AP {tuple(rec['ap'])}, LoS {s['los_fraction']:.0%} of "
                  f"{s['free_cells']} free cells, median SNR {s['snr_db']['median']:.1f} dB, median p_success "
                  f"{s['p_success']['median']:.3f} ({rec['bits']} bit on {rec['rbs']} RB)")
    if args.json:
        json.dump(rec, sys.stdout)
        sys.stdout.write("\n")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("radio", help="inspect the radio model (link budget, radio map)")
    sub = p.add_subparsers(dest="radio_command", metavar="SUBCOMMAND")
    sub.required = True

    lk = sub.add_parser("link", help="link budget and FBL loss of one packet at one distance")
    lk.add_argument("--distance", type=float, required=True, help="Tx-Rx distance in metres")
    lk.add_argument("--nlos", action="store_true", help="non-line-of-sight (default: LoS)")
    lk.add_argument("--bits", type=int, default=None, help="packet size in bits (default: the real message size)")
    lk.add_argument("--peers", type=int, default=0, help="FOV peers, for the default message size (default 0)")
    lk.add_argument("--rbs", type=int, default=1, help="resource blocks (default 1)")
    lk.add_argument("--json", action="store_true", help="print one JSON object")
    _add_radio_params(lk)
    lk.set_defaults(func=cmd_link)

    mp = sub.add_parser("map", help="draw the SNR field over a map (and per-cell SNR / p_success with --json)")
    mp.add_argument("--map", required=True, help="map name, .map path or gen: spec")
    mp.add_argument("--maps-dir", default=None, help="directory searched for map names")
    mp.add_argument("--out", default=None, help="PNG to write (default radio.png unless --json)")
    mp.add_argument("--json", action="store_true", help="print per-cell SNR and p_success as JSON")
    mp.add_argument("--seed", type=int, default=0, help="shadowing seed (default 0)")
    mp.add_argument("--ap", default=None, help="AP cell ROW,COL (default: map centre)")
    mp.add_argument("--cell-size-m", type=float, default=RadioConfig().cell_size_m, help="cell size in metres")
    mp.add_argument("--no-shadowing", action="store_true", help="no log-normal shadowing")
    mp.add_argument("--no-fading", action="store_true", help="p_success without Rayleigh-fading average")
    mp.add_argument("--bits", type=int, default=None, help="packet size in bits (default: the real message size)")
    mp.add_argument("--peers", type=int, default=0, help="FOV peers, for the default message size (default 0)")
    mp.add_argument("--rbs", type=int, default=1, help="resource blocks (default 1)")
    _add_radio_params(mp)
    mp.set_defaults(func=cmd_map)
