"""The composition root: settings -> encoder, store, index, use cases -> a bound gRPC server.

:func:`create_server` does all the slow work (loading the model, opening the store, loading or
rebuilding the index) before it returns; health reports ``SERVING`` only after
:meth:`MapServer.start` and ``NOT_SERVING`` from the moment :meth:`MapServer.stop` begins draining.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent import futures
from dataclasses import replace
from typing import Sequence

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from sgalign.v1 import map_service_pb2, map_service_pb2_grpc
from sgalign_server.encoding import FragmentEncoder, calibrated_threshold, merge_verdict
from sgalign_server.maps import Maps, MapsConfig
from sgalign_server.matching.global_map import MergeConfig
from sgalign_server.matching.verify import MERGE_VERIFY, VerifyConfig
from sgalign_server.process_tuning import one_blas_thread
from sgalign_server.service.servicer import MapServicer, ServiceLimits
from sgalign_server.service.settings import Settings

log = logging.getLogger(__name__)
SERVICE_NAME = map_service_pb2.DESCRIPTOR.services_by_name["MapService"].full_name
DEFAULT_OVERLAP_THRESHOLD = 0.4  # SGAligner's code, used when the model carries no calibrated value


def load_model(spec: str) -> FragmentEncoder:
    """``"baseline"``, a checkpoint path, ``"shipped"`` (the weights shipped in the package; an
    error when they are not installed), or ``""``: the shipped model when installed, else the
    baseline (with a warning)."""
    from sgalign_server.matching.baseline import BaselineEncoder

    if spec == "baseline":
        encoder: FragmentEncoder = BaselineEncoder()
    elif spec:
        from sgalign_server.model.encoder import load_encoder

        encoder = load_encoder(None if spec == "shipped" else spec)
    else:
        try:
            from sgalign_server.model.encoder import load_encoder, shipped_weights_path

            if not shipped_weights_path().is_file():
                raise FileNotFoundError(shipped_weights_path())
            encoder = load_encoder(None)
        except (ImportError, FileNotFoundError) as e:
            log.warning("the shipped model is not available (%s); using the non-learned baseline encoder", e)
            encoder = BaselineEncoder()
    log.info("encoder %s version %s (dim %d)", encoder.name, encoder.version, encoder.dim)
    return encoder


def overlap_threshold_of(encoder: FragmentEncoder, configured: float | None) -> float:
    if configured is not None:
        return float(configured)
    value = calibrated_threshold(encoder)
    return value if value is not None else DEFAULT_OVERLAP_THRESHOLD


def merge_config_of(encoder: FragmentEncoder) -> MergeConfig:
    """The merge configuration: the learned merge verdict fitted for ``encoder`` when its
    checkpoint carries one (``sgalign-server fit-verdict``), else the evidence rules."""
    verdict = merge_verdict(encoder)
    log.info("merge verdict: %s", f"learned (threshold {verdict.threshold})" if verdict else "evidence rules")
    return MergeConfig(verify=replace(MERGE_VERIFY, verdict=verdict))


def check_model_versions(store, encoder: FragmentEncoder) -> None:  # noqa: ANN001 - a store.Store
    """Refuse to serve when some stored nodes lack embeddings of this encoder's version."""
    versions = store.model_versions()
    total = sum(m.num_nodes for m in store.list_maps())
    missing = total - versions.get(encoder.version, 0)
    if missing > 0:
        others = ", ".join(sorted(v for v in versions if v != encoder.version)) or "none"
        raise RuntimeError(
            f"{missing} stored node(s) have no embeddings of {encoder.name} {encoder.version} (stored versions: "
            f"{others}); run `sgalign-server reindex` with the same --model/--db/--data-dir first "
            "(one index never mixes versions)"
        )


class MapServer:
    """A bound, not yet started gRPC server with everything it serves."""

    def __init__(self, server: grpc.Server, health_servicer: health.HealthServicer, maps: Maps, settings: Settings):
        self.grpc_server, self.health, self.maps, self.settings = server, health_servicer, maps, settings
        self._stopped = threading.Event()
        self.follower = None  # index/follower.py, when settings.follow_interval_s > 0
        self.warmer: threading.Thread | None = None  # builds the maps' merge state after start (warm_merge)

    def start(self) -> None:
        self.grpc_server.start()
        if self.settings.follow_interval_s > 0:  # catch up with writes of other replicas
            from sgalign_server.index.follower import IndexFollower

            watcher = getattr(self.maps, "merge_watcher", None)
            self.follower = IndexFollower(self.maps.index, self.maps.store, self.settings.follow_interval_s, watcher)
            self.follower.start()
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info("serving %s", SERVICE_NAME)
        if self.settings.warm_merge:
            self.warmer = threading.Thread(target=self._warm_merge_state, name="warm-merge", daemon=True)
            self.warmer.start()

    def _warm_merge_state(self) -> None:
        """Build every stored map's merge state, one map at a time: an upload to a map being built
        waits for it, as it would on the map's first use; in the merge child (one request at a
        time) an upload to another map waits for the map being built and goes in before the next."""
        t0 = time.monotonic()
        try:
            maps = sorted(m.map_id for m in self.maps.store.list_maps())
            built = []
            for map_id in maps:
                if self._stopped.is_set():
                    return
                built += self.maps.merger.warm([map_id])
        except Exception:  # noqa: BLE001 - best effort: a map not built here is built on first use
            if not self._stopped.is_set():
                log.warning("warming the merge state failed; maps are built on first use", exc_info=True)
            return
        if built:
            replayed = sum(self.maps.merger.replayed(m) or 0 for m in built)
            log.info("merge state of %d map(s) rebuilt from the store in %.1f s (%d fragment(s) replayed from "
                     "their merge records)", len(built), time.monotonic() - t0, replayed)

    def stop(self, grace: float | None = None) -> None:
        """Drain (health NOT_SERVING, in-flight calls get ``grace`` seconds), save the index, close."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.health.enter_graceful_shutdown()
        self.grpc_server.stop(self.settings.grace_s if grace is None else grace).wait()
        if self.follower is not None:
            self.follower.stop()
        try:
            self.maps.close_records()  # the merge records still queued, while the store is open
            self.maps.index.save(self.settings.snapshot_path)
        finally:
            if getattr(self, "security", None) is not None:
                self.security.close()
            self.maps.store.close()
            if getattr(self, "owns_encoder", False):
                _close_encoder(self.maps.encoder)
            _close_encoder(self.maps.merger)  # a merge process (merge_process.py), if any
        log.info("stopped")

    def wait_for_termination(self, timeout: float | None = None) -> bool:
        return self.grpc_server.wait_for_termination(timeout)


def create_server(settings: Settings, encoder: FragmentEncoder | None = None,
                  interceptors: Sequence[grpc.ServerInterceptor] = ()) -> tuple[MapServer, int]:
    """Build the server for ``settings`` and bind it; returns it (not started) and the bound port.

    ``encoder`` overrides ``settings.model`` (tests pass one to share its load across servers);
    ``interceptors`` run on every call, in order (one per concern: auth, metrics, ...). With
    ``settings.encode_processes`` > 0 and no ``encoder`` the model runs in that many child
    processes (service/encode_process.py), stopped by :meth:`MapServer.stop`.
    """
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    import faiss

    faiss.omp_set_num_threads(max(1, settings.faiss_threads))
    one_blas_thread()
    import torch

    torch.set_num_threads(settings.torch_threads)
    owned = None
    if encoder is None and settings.encode_processes > 0:  # the model loads in the children
        from sgalign_server.service.encode_process import ProcessEncoder

        encoder = owned = ProcessEncoder(settings.model, settings.encode_processes, torch_threads=settings.torch_threads)
    if encoder is None:
        encoder = load_model(settings.model)
        warm_up = getattr(encoder, "warm_up", None)
        if callable(warm_up):  # torch's and the text model's lazy set-up, before the first request
            warm_up()
    try:
        map_server, port = _create_server(settings, encoder, interceptors)
    except BaseException:
        if owned is not None:
            owned.close()
        raise
    map_server.owns_encoder = owned is not None  # closed by stop()
    return map_server, port


def _close_encoder(encoder) -> None:  # noqa: ANN001 - a FragmentEncoder
    close = getattr(encoder, "close", None)
    if callable(close):
        close()


def _create_server(settings: Settings, encoder: FragmentEncoder,
                   interceptors: Sequence[grpc.ServerInterceptor]) -> tuple[MapServer, int]:
    from sgalign_server.index.faiss_index import FaissIndex
    from sgalign_server.store.repository import Store

    store = Store.open(settings.db_url)
    try:
        check_model_versions(store, encoder)
        if settings.index_backend == "milvus":
            from sgalign_server.index.milvus_index import MilvusIndex

            index = MilvusIndex.open(store, settings.milvus_uri or str(settings.data_dir / "milvus.db"),
                                     encoder.dim, encoder.version)
        else:
            index = FaissIndex.open(store, settings.snapshot_path, encoder.dim, encoder.version,
                                    threads=settings.faiss_threads, idle_threads=settings.faiss_idle_threads,
                                    nprobe=settings.nprobe)
    except BaseException:
        store.close()
        raise
    merge = merge_config_of(encoder)
    # The overlap question takes the merge's learned verdict too (with its own score threshold): the
    # evidence rules said "overlaps" for look-alike rooms the merge refused (docs/RESULTS.md, 0z).
    # Registered whatever the score, as evaluate measures it (the verdict is no below the gate).
    question = replace(VerifyConfig(), verdict=merge.verify.verdict,
                       skip_registration_below_score=merge.verify.verdict is None)
    maps = Maps(store, index, encoder, MapsConfig(overlap_threshold=overlap_threshold_of(encoder, settings.overlap_threshold),
                                                  max_top_k=settings.request_limits.max_top_k, merge=merge,
                                                  verify=question))
    if settings.merge_process:  # the merge state in a child process on the same database
        from sgalign_server.merge_process import ProcessMerger

        try:
            maps.merger = ProcessMerger(settings.db_url, encoder.version, maps.config.merge, maps.config.cache_fragments)
        except BaseException:
            store.close()
            raise
    if settings.follow_interval_s > 0 and hasattr(maps, "merger"):  # replicas: merge state follows the store
        from sgalign_server.index.follower import MergeStateWatcher

        maps.merge_watcher = MergeStateWatcher(store, maps.merger)
    from sgalign_server.service import security, tls

    try:  # auth, metrics, request limits; the loopback rule (service/security.py)
        guard = security.install(settings, store, maps)
    except BaseException:
        store.close()
        raise
    options = [
        ("grpc.max_receive_message_length", settings.max_message_bytes),
        # replies may be as large as a streamed upload (GetFragment of a big fragment)
        ("grpc.max_send_message_length", max(settings.max_message_bytes, settings.max_stream_bytes + (1 << 20))),
        ("grpc.so_reuseport", 0),
    ]
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=settings.workers, thread_name_prefix="rpc"),
                         options=options, interceptors=[*guard.interceptors, *interceptors])
    map_service_pb2_grpc.add_MapServiceServicer_to_server(
        MapServicer(maps, ServiceLimits(settings.limits, settings.max_stream_bytes)), server)
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = f"{settings.host}:{settings.port}"
    port = tls.bind(server, address, settings.security.tls)
    if port == 0:
        guard.close()
        store.close()
        raise RuntimeError(f"could not bind {address}")
    log.info("bound %s:%d (store %s, %d workers)", settings.host, port, _redact(settings.db_url), settings.workers)
    map_server = MapServer(server, health_servicer, maps, settings)
    map_server.security = guard  # metrics_port, metrics, authenticator; closed by stop()
    return map_server, port


def _redact(url: str) -> str:
    """A database URL without its password, for logs."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)
