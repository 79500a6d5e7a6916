"""Muscles of the tongue models: the reference fibres as a mesh-independent muscle field
(:mod:`.field`), element muscles resampled from it (:mod:`.elements`), ArtiSynth's string
muscles (:mod:`.strings`), the element-stress calibration (:mod:`.calibration`), the two
tongue models and their forward simulation (:mod:`.model`, :mod:`.schedule`)."""
