"""``worker_init`` for bench_pool's ``_sync`` runs: every render worker waits at its first
chunk until all of them have reached theirs, so that the render's ``render_s`` (all
workers ready until the image is complete) is the pure parallel phase.

Spawned render workers import the top-level ``qnet_addon``; this wraps its
``CameraSpec.rays_for_pixels``, which a worker calls once per chunk.
"""
import threading


def start_together(barrier):
    from qnet_addon.io.camera import CameraSpec

    real = CameraSpec.rays_for_pixels
    waiting = [True]

    def rays_for_pixels(self, *args, **kwargs):
        if waiting[0]:
            waiting[0] = False
            try:
                barrier.wait(timeout=300)
            except threading.BrokenBarrierError:
                pass                       # a worker is missing: run on rather than hang
        return real(self, *args, **kwargs)

    CameraSpec.rays_for_pixels = rays_for_pixels
