"""A drfsearch client written only from the .proto files, to prove the contract works outside Rust.

Usage: python3 client.py PROTO_DIR ADDRESS POLICY_VERSION DATASET_PATH START_FRAME

Generates Python stubs from PROTO_DIR with grpcio-tools into a temporary folder, submits a batch
of one dataset scene (4 DRF agents, 20 steps), waits for it with WatchBatch, reads every
combination result with GetSceneResults and prints one JSON object on stdout:
{"batch_id", "status", "results": [{"index", "cost", "distance", "accidents"}], "critical"}.
Exits non-zero with a message on stderr on any failure.
"""

import importlib
import json
import sys
import tempfile


def generate_stubs(proto_dir: str, out_dir: str) -> None:
    import grpc_tools
    from grpc_tools import protoc

    # grpcio-tools ships the well-known types (google/protobuf/*.proto) in its _proto folder.
    include = grpc_tools.__path__[0] + "/_proto"
    files = [
        f"drfsearch/v1/{name}.proto"
        for name in ("scenario", "settings", "results", "search_service", "work_service")
    ]
    rc = protoc.main(
        ["protoc", f"-I{proto_dir}", f"-I{include}", f"--python_out={out_dir}", f"--grpc_python_out={out_dir}", *files]
    )
    if rc != 0:
        raise SystemExit(f"protoc failed with {rc}")


def main() -> None:
    proto_dir, address, policy, dataset, start = sys.argv[1:6]
    out = tempfile.mkdtemp(prefix="drfsearch-py-")
    generate_stubs(proto_dir, out)
    sys.path.insert(0, out)
    import grpc

    pb = importlib.import_module("drfsearch.v1.search_service_pb2")
    settings_pb = importlib.import_module("drfsearch.v1.settings_pb2")
    rpc = importlib.import_module("drfsearch.v1.search_service_pb2_grpc")

    channel = grpc.insecure_channel(address)
    grpc.channel_ready_future(channel).result(timeout=10)
    stub = rpc.SearchServiceStub(channel)
    request = pb.SubmitBatchRequest(
        scenes=[pb.SceneInput(dataset=pb.DatasetSceneRef(dataset_path=dataset, scene_index=0, start_frame=int(start)))],
        settings=settings_pb.SearchSettings(agents=4, radius_m=60.0, steps=20),
        policy_version=policy,
        idempotency_key="python-client-1",
        label="from python",
    )
    submitted = stub.SubmitBatch(request, timeout=30)
    again = stub.SubmitBatch(request, timeout=30)
    if again.batch_id != submitted.batch_id:
        raise SystemExit(f"retried submit gave a second batch: {again.batch_id} != {submitted.batch_id}")

    finished = None
    for event in stub.WatchBatch(pb.WatchBatchRequest(batch_id=submitted.batch_id), timeout=120):
        if event.finished:
            finished = event
            break
    if finished is None:
        raise SystemExit("WatchBatch ended before the batch finished")

    batch = stub.GetBatch(pb.GetBatchRequest(batch_id=submitted.batch_id), timeout=30)
    scene = batch.scenes[0]
    results = []
    start_index = 0
    while True:
        page = stub.GetSceneResults(
            pb.GetSceneResultsRequest(scene_id=scene.scene_id, start_index=start_index, limit=1000, omit_series=True),
            timeout=30,
        )
        for r in page.results:
            results.append(
                {"index": r.index, "cost": r.cost, "distance": r.terms.distance, "accidents": r.terms.accidents}
            )
        if not page.HasField("next_start_index"):
            break
        start_index = page.next_start_index
    print(
        json.dumps(
            {
                "batch_id": submitted.batch_id,
                "status": pb.BatchStatus.Name(batch.batch.status),
                "results": results,
                "critical": scene.critical.index if scene.HasField("critical") else None,
            }
        )
    )


if __name__ == "__main__":
    main()
