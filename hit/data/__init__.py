"""hit.data: loaders (source formats -> hit.schema.Tracks), paper-protocol windows, dataset stats. numpy only."""
