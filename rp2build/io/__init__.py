"""Writers at the edge: atomic files, completion markers, shards and manifests."""
