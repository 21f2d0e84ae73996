"""Getting a job ready to stream (``PrintController._prepare``): the pipeline on the warm workers, the parts'
serial marks (issue 22), the exclusions kept from before, the fired ledger's feed (issue 23). Store reads
run on worker threads: nothing here blocks the loop."""
from __future__ import annotations

import asyncio

from .. import exclusion, ledger, serials
from ..pipeline import RevolutionPipeline
from .base import PrintError

__all__ = ["Preparing"]


class Preparing:
    """Mixin of :class:`.controller.PrintController` (its state is the controller's)."""

    async def _prepare(self, job: dict) -> None:
        """Model, codec, pipeline started; raises PrintError/PipelineError naming what is wrong."""
        model = self._model_of(job)
        units = dict(job.get("options") or {}).get("units")
        self.codec = self._resolve_codec()
        self._pipe = RevolutionPipeline(model, self.machine, workers=self.cfg.workers, units=units,
                                        lookahead_revs=self.cfg.lookahead_revs, record_dir=self.cfg.record_dir,
                                        codec=self.codec, worker_delay_s=self.worker_delay_s,
                                        mp_context=self.mp_context, pool=self.workers)
        self._pipe.mark_texts = await serials.mark_texts(self.store, job, self.cfg.serial_pattern, self.machine)
        self.info = await self._pipe.start()
        serials.driver_event(self.storeguard, self.job_id, getattr(self.link, "info", None))  # firmware, protocol
        # parts excluded earlier (before a pause, a crash or a restart): they stay out
        self._pipe.exclusions = exclusion.exclusions_of(await asyncio.to_thread(self.store.get_job, job["id"]))
        ledger.feed_for(self.store).job(self.job_id, self._pipe)   # fired counts from here (issue 23)
        if len(self.info.revolutions) == 0:
            raise PrintError(f"job {self.job_id}: the model holds no material inside the printable "
                             f"annulus ({self.machine.r_min_mm:.1f}..{self.machine.r_max_mm:.1f} mm)")
