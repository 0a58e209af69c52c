"""SimGripper: width/speed/force limits, fin-ray edges that deform on contact, lifting."""

from __future__ import annotations

import numpy as np
import pytest

from hw.errors import NotApprovedError
from hw.types import GripperCommand

from ._support import Guard, build, run


def _deviation(gt: object) -> tuple[float, float]:
    left = np.abs(gt.left - gt.left_rest)  # type: ignore[attr-defined]
    right = np.abs(gt.right - gt.right_rest)  # type: ignore[attr-defined]
    both = np.vstack([left, right])
    return float(both[:, 0].max()), float(both[:, 2].max())


def test_speed_and_width_limits_and_free_space_edges_stay_straight() -> None:
    hal, world, clock = build()

    async def main() -> None:
        gr, guard = hal.gripper, Guard()
        await gr.open()
        try:
            s0 = await gr.read_state()
            assert s0.width == pytest.approx(gr.width_range[1], abs=1e-4)
            dx, dz = _deviation(world.edge_ground_truth())
            assert dx < 1e-4 and dz < 1e-4
            await gr.move(guard.grip(0.06, speed=1.0, force=20.0))  # speed clamped to max_speed
            speeds = []
            for _ in range(50):
                clock.advance(0.01)
                speeds.append(abs((await gr.read_state()).speed))
            assert max(speeds) <= gr.max_speed * 1.1
            st = await gr.read_state()
            assert st.width == pytest.approx(0.06, abs=1e-3) and not st.moving
            gt = world.edge_ground_truth()
            assert not gt.in_contact
            dx, dz = _deviation(gt)
            assert dx < 5e-4 and dz < 5e-4  # open in free space: ~0
            await gr.move(guard.grip(1.0))  # clamped to width_max
            clock.advance(0.5)
            assert (await gr.read_state()).width == pytest.approx(gr.width_range[1], abs=1e-3)
            with pytest.raises(NotApprovedError):
                await gr.move(GripperCommand(0.01, 0.1, 10.0))  # type: ignore[arg-type]
        finally:
            await gr.close()

    run(main())


def test_closing_on_the_box_deforms_the_edges_and_lifts_it() -> None:
    hal, world, clock = build()

    async def main() -> None:
        arm, gr, guard = hal.arm, hal.gripper, Guard()
        await arm.open()
        await gr.open()
        try:
            s0 = await arm.read_state()
            down = s0.tcp_pose.copy()
            down[2] = world.config.sim.table_height + 0.012
            await arm.servo(guard.servo((clock.t + 0.6, down)))
            clock.advance(0.8)
            await gr.move(guard.grip(0.0, speed=0.1, force=15.0))
            clock.advance(1.0)
            st = await gr.read_state()
            assert st.force == pytest.approx(15.0, rel=0.05)  # force-limited squeeze
            assert st.width < world.config.sim.object.width  # the fingers wrapped around it
            gt = world.edge_ground_truth()
            assert gt.in_contact
            dx, _ = _deviation(gt)
            assert dx > 1e-3
            assert gt.contact_force_left[0] < -5.0 and gt.contact_force_right[0] > 5.0  # squeezed from both sides
            z0 = world.object_pose()[2]
            up = down.copy()
            up[2] += 0.10
            await arm.servo(guard.servo((clock.t + 0.5, up)))
            clock.advance(1.0)
            assert world.object_pose()[2] - z0 == pytest.approx(0.10, abs=0.01)
            # a tangential load along G's z bends the fingers out of plane (z-deformation)
            _, dz0 = _deviation(world.edge_ground_truth())
            g_z = world.T_base_groot()[:3, 2]
            bid = world.object_bodies["object"]
            with world.lock:
                world.data.xfrc_applied[bid, :3] = 4.0 * g_z
            clock.advance(0.4)
            _, dz1 = _deviation(world.edge_ground_truth())
            with world.lock:
                world.data.xfrc_applied[bid, :3] = 0.0
            assert dz0 < 5e-4 < 1e-3 < dz1
        finally:
            await gr.close()
            await arm.close()

    run(main())
