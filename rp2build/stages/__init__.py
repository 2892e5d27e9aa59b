"""The pipeline stages, one ``run(config) -> int`` each (exit status), one unit of work per segment.

Data flows one way: ``extract`` (Waymo v2 -> compact per-segment intermediates) -> ``fit_planes`` (road plane
per frame) -> ``build_samples`` (the sample shards) -> ``make_splits`` (manifests, ``dataset.json``). No stage
imports another; they meet only through the files of ``docs/stages.md`` under ``OUT/<stage>/<split>/<segment>/``.
"""
