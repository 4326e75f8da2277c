"""A ground station's mission for the mission tests: planned and uploaded with MAVSDK's mission
plugin (the independent client), downloaded back with it; the same mission for the bridge and
for real PX4 SITL (a small one: take-off 3 m, 4 m north with a 1 s hold, 4 m east at 2 m/s,
land)."""

from __future__ import annotations

import math
import threading

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan
from mavsdk.plugins.telemetry.telemetry import Telemetry

M_PER_DEG_LAT = 111194.9


def small_mission(lat: float, lon: float) -> list[MissionItem]:
    dlat = 4.0 / M_PER_DEG_LAT
    dlon = 4.0 / (M_PER_DEG_LAT * math.cos(math.radians(lat)))
    nan = float("nan")

    def item(la, lo, alt, action=MissionItem.VehicleAction.NONE, loiter=nan, speed=nan, acc=nan):
        return MissionItem(latitude_deg=la, longitude_deg=lo, relative_altitude_m=alt, speed_m_s=speed,
                           is_fly_through=False, gimbal_pitch_deg=nan, gimbal_yaw_deg=nan,
                           camera_action=MissionItem.CameraAction.NONE, loiter_time_s=loiter,
                           camera_photo_interval_s=nan, acceptance_radius_m=acc, yaw_deg=nan,
                           camera_photo_distance_m=nan, vehicle_action=action)
    return [item(lat, lon, 3.0, MissionItem.VehicleAction.TAKEOFF),
            item(lat + dlat, lon, 3.0, loiter=1.0, acc=0.5),
            item(lat + dlat, lon + dlon, 3.0, speed=2.0),
            item(lat + dlat, lon + dlon, 3.0, MissionItem.VehicleAction.LAND)]


def upload_with_mavsdk(url: str, timeout_s: float = 30.0) -> dict:
    """Connect as a ground station, read home, upload the small mission about it, download it
    again. Returns what was sent and what came back."""
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(url)
        system = sdk.first_autopilot(timeout_s)
        assert system is not None, f"MAVSDK found no autopilot on {url}"
        tel = Telemetry(system)
        cv = threading.Condition()
        box = {}

        def on_home(h, _):
            with cv:
                box["home"] = h
                cv.notify_all()
        tel.subscribe_home(on_home)
        with cv:
            assert cv.wait_for(lambda: "home" in box, timeout_s), "no home position from the vehicle"
        home = box["home"]
        items = small_mission(home.latitude_deg, home.longitude_deg)
        mission = Mission(system)
        mission.upload_mission(MissionPlan(items))
        back = mission.download_mission()
        return {"home": (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m), "sent": items,
                "downloaded": back.mission_items}
    finally:
        sdk.destroy()
