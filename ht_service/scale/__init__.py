"""Scale-out on existing engines (docs/serving.md, *Scale-out*): HAProxy in front of several
server replicas for live robots (:mod:`ht_service.scale.haproxy`), Ray for offline scoring
(:mod:`ht_service.scoring_ray`)."""
