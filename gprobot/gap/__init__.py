"""Sim-to-real gap diagnosis: where the gap lies, which effect causes it, how far it shrinks.

Modules (the diagnosis never imports :mod:`truth`)::

    recorder  pseudo-realities: run controllers in a simulator carrying hidden
              effects and write run logs as the B21 bridge would
    truth     sealed truth files (imported only by the recorder and the scorer)
    replay    where: the logs replayed against the simulator, part by part
              (sensing, decision, actuation/timing, odometry, behaviour)
    fit       which: each library effect fitted to the logs, ranked on held-out
              runs, and a verdict (identified / ambiguous / unexplained)
    closure   how far: the gap before and after at every level, and transfer
    report    JSON document, Markdown report and figures
    diagnosis the orchestration behind ``gprobot diagnose``
"""
