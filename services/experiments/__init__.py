"""The experiments library: the paper's grids and the benches' job lists, the one runner they go
through (the control plane's sweep store, on the process pool or on Ray), the statistics, the
verdicts on the paper's claims, the reports and the figures.

``services.cli`` parses arguments and prints; everything it prints is computed here. Floors: this
package sits between the CLI and the control plane (it imports the control plane and below,
nothing below imports it).

Modules: :mod:`.stats` (the 95 % intervals, the one paired-difference and one ``holds`` rule),
:mod:`.grids` (the paper's grid, defined once, and every part's sweeps), :mod:`.sweeps` (the one
runner), :mod:`.verdicts`, :mod:`.reports`, :mod:`.figures`, :mod:`.training` (the reproduction's
cloud trainings), and one module per bench (:mod:`.hybrid`, :mod:`.planners`, :mod:`.pogema`,
:mod:`.backends`) with the references they compare against (:mod:`.pymapf_ref`,
:mod:`.pogema_ref`, :mod:`.fanout`), and the benches of the emulator itself (:mod:`.sim_bench`,
:mod:`.radio_bench`, :mod:`.local_bench`, :mod:`.api_bench`, :mod:`.service_bench`). Optional
dependencies (POGEMA, pymapf) load lazily.
"""
