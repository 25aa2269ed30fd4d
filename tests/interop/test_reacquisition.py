"""Coverage and the re-acquisition list from an independent peer: a grpcio
client calls Reacquisition during the stack and reads the list EndSession
returns, and the Python mcap readers decode every /reacquisition record."""
import grpc
from conftest import Server, assert_served
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_grpc_mcap import SPACING, THICKNESS, constant_calibration, navigator

SLICES = 6


def test_reacquisition_reaches_grpcio_and_the_recording(tmp_path, stubs):
    pb2, pb2_grpc = stubs
    # As in the confidence test: with the agreement check off and a constant
    # calibration, the permissive bundle's estimates of a still head are OK,
    # so the server has a trusted brain to measure coverage on.
    s = Server(tmp_path, "[safety]\nmin_axis_agreement = 0.0\nmax_orthogonality_residual = 4.0\nmax_brain_ml = 1.0e6\n",
               calibration=constant_calibration(0.2, 0.4, views=0))
    try:
        with grpc.insecure_channel(s.target) as ch:
            stub = pb2_grpc.PoseFeedbackStub(ch)
            plan = pb2.StackPlan(
                parallel=pb2.ParallelStack(orientation=pb2.SLICE_ORIENTATION_AXIAL, slices=SLICES),
                thickness_mm=THICKNESS, spacing_mm=SPACING)
            sid = stub.StartSession(pb2.StartSessionRequest(client_name="grpcio", plan=plan)).session_id
            previous = None
            for k in range(SLICES):
                n = navigator(pb2, sid, 0)
                n.index, n.acquisition_time_s = k, 3.0 * k
                if previous is not None:
                    n.previous_slice.CopyFrom(previous)
                r = stub.Estimate(n)
                assert_served(pb2, r, k)
                previous = r.next_plane
            during = stub.Reacquisition(pb2.ReacquisitionRequest(session_id=sid, count=2, last_slice=previous))
            end = stub.EndSession(pb2.EndSessionRequest(session_id=sid, reacquire_count=2, last_slice=previous))
            try:
                stub.Reacquisition(pb2.ReacquisitionRequest(session_id=sid))
                raise AssertionError("an ended session has no list")
            except grpc.RpcError as e:
                assert e.code() == grpc.StatusCode.NOT_FOUND, e
        for lst in (during, end.reacquisition):
            assert lst.session_id == sid
            assert lst.slices_acquired == SLICES
            assert lst.HasField("coverage_gap") and 0.0 <= lst.coverage_gap <= 1.0
            assert lst.brain_voxels > 0 and lst.grid_mm == 2.0
            assert len(lst.slices) <= 2
            for sl in lst.slices:
                assert 0 <= sl.slice_index < SLICES
                assert sl.reason != pb2.REACQUIRE_REASON_UNSPECIFIED
        assert [x.slice_index for x in during.slices] == [x.slice_index for x in end.reacquisition.slices]
        with open(end.recording, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            recorded = [d for _, ch, _, d in reader.iter_decoded_messages() if ch.topic == "/reacquisition"]
        assert len(recorded) == 2
        assert type(recorded[0]).DESCRIPTOR.full_name == "e3pose.v1.ReacquisitionList"
        assert recorded[1].coverage_gap == end.reacquisition.coverage_gap
    finally:
        s.stop()
