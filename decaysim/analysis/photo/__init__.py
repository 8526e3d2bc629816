"""From photographs back to the body: region-to-region comparison (:mod:`.regions`),
chromophore estimates of photographed skin (:mod:`.estimate`) and time since death against a
family of runs (:mod:`.inverse`)."""
