"""fatjax.util.imports: two threads' imports run one at a time (fatjax-tune's setup imports its plotting
beside the method's thread, whose pycma imports matplotlib.pyplot too)."""

import threading
import time

import fatjax.util.imports as imports


def test_two_threads_imports_never_overlap(monkeypatch):
    inside, overlaps, done = [], [], []

    def slow_import(name):  # stands for a long import (matplotlib: about 0.45 s)
        inside.append(name)
        if len(inside) > 1:
            overlaps.append(tuple(inside))
        time.sleep(0.05)
        inside.remove(name)
        done.append(name)
        return name

    monkeypatch.setattr(imports.importlib, "import_module", slow_import)
    start = threading.Barrier(2)

    def other():
        start.wait()
        imports.import_serially("cma")

    t = threading.Thread(target=other)
    t.start()
    start.wait()
    imports.import_serially("fatjax.studies.plots")
    t.join()
    assert sorted(done) == ["cma", "fatjax.studies.plots"] and overlaps == []


def test_the_tuner_imports_its_plotting_and_pycma_through_it(monkeypatch):
    from tuning.report import import_plotting

    seen = []
    monkeypatch.setattr(imports, "import_serially", lambda name: seen.append(name))
    import_plotting()
    assert seen == ["fatjax.studies.plots"]
    # CMA-ES (and sqp's exploration, which runs it) imports pycma in the method's warm-up thread
    import inspect

    from tuning.methods import Cmaes

    src = inspect.getsource(Cmaes.init)
    assert 'import_serially("cma")' in src and "import cma" not in src
