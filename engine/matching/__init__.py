"""Pairwise registration: candidate pairs (:mod:`engine.matching.pairs`), scan preparation
(:mod:`engine.matching.preprocess`, :mod:`engine.matching.resolution`), the matchers (:mod:`engine.matching.classical`,
:mod:`engine.matching.odin_matcher`), shared verification (:mod:`engine.matching.verification`,
:mod:`engine.matching.decision`), the pair cache (:mod:`engine.matching.cache`) and hand alignment
(:mod:`engine.matching.manual`). Each matcher returns a :class:`engine.matching.result.PairResult` for a pair of prepared scans."""
