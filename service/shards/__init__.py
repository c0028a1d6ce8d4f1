"""Past one process: shard actors on Ray, each serving the HTTP contract itself, behind one ingress
that routes by world id; failover from each world's kept snapshot; models pushed to every shard.
Only `serve --shards` or `--ray-address` imports this package (and Ray)."""
