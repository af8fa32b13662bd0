"""Datasets: nuScenes / KITTI / custom frames → seeded GNSS priors → sample sets → torch loader.

Stages, one module each: :mod:`~uvilar.datasets.frames` (the Frame / Camera records),
:mod:`~uvilar.datasets.nuscenes`, :mod:`~uvilar.datasets.kitti`,
:mod:`~uvilar.datasets.custom` (adapters), :mod:`~uvilar.datasets.crs` (poses between
CRSs), :mod:`~uvilar.datasets.noise` (named, seeded noise models),
:mod:`~uvilar.datasets.prepare` (filtering + priors), :mod:`~uvilar.datasets.samples`
(the on-disk format), :mod:`~uvilar.datasets.loader` (``LocalizationDataset`` +
``collate``, the :mod:`uvilar.batch` contract) and :mod:`~uvilar.datasets.plot`.
Nothing is imported here, so ``import uvilar.datasets`` stays cheap (torch is only
needed by the loader).
"""
