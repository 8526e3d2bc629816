"""From photographs back to the body: region-to-region comparison (:mod:`.regions`) and
chromophore estimates of photographed skin (:mod:`.estimate`)."""
