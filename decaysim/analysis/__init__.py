"""Analysis of outputs: photograph comparison (:mod:`.compare`), the ColorChecker validation
(:mod:`.colorchecker`), the validation suite against the thesis and the literature
(:mod:`.validation`) and the benchmarks (:mod:`.benchmarks`)."""
