// The C ABI between sumo-traci (Rust) and libsumo, SUMO's TraCI API compiled into this process
// (feature `libsumo`; built by build.rs against the eclipse-sumo wheel's headers and libsumocpp.so).
//
// libsumo's functions take and return C++ standard-library types and report errors by throwing, neither of
// which may cross into Rust. So every function here catches everything, keeps the message for
// `sumo_traci_last_error`, and returns 0 on success, 1 on failure. One step's whole result (time, every vehicle
// with seven variables, departed / arrived / colliding ids, collision records) is written into one buffer
// owned here, in the layout `src/libsumo.rs` decodes: native-endian u32 counts and lengths, f64 values,
// strings as u32 length + bytes. The buffer stays valid until the next call.

#include <libsumo/libsumo.h>

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstdint>
#include <cstring>
#include <exception>
#include <string>
#include <vector>

namespace {

std::string last_error;
std::string step_buffer;

void put_u32(std::string& out, std::uint32_t value) {
    out.append(reinterpret_cast<const char*>(&value), sizeof value);
}

void put_f64(std::string& out, double value) {
    out.append(reinterpret_cast<const char*>(&value), sizeof value);
}

void put_string(std::string& out, const std::string& text) {
    put_u32(out, static_cast<std::uint32_t>(text.size()));
    out.append(text);
}

void put_strings(std::string& out, const std::vector<std::string>& texts) {
    put_u32(out, static_cast<std::uint32_t>(texts.size()));
    for (const std::string& text : texts) {
        put_string(out, text);
    }
}

// Runs `body`; a thrown error becomes status 1 and the text of `sumo_traci_last_error`.
template <typename Body>
int guarded(const char* what, Body body) {
    try {
        body();
        return 0;
    } catch (const libsumo::TraCIException& e) {
        last_error = std::string(what) + ": " + e.what();
    } catch (const std::exception& e) {
        last_error = std::string(what) + ": " + e.what();
    } catch (...) {
        last_error = std::string(what) + ": unknown C++ exception";
    }
    return 1;
}

std::string id_of(const char* id, std::size_t len) {
    return std::string(id, len);
}

}  // namespace

extern "C" {

// The text of the last failure (valid until the next failing call).
void sumo_traci_last_error(const char** text, std::size_t* len) {
    *text = last_error.data();
    *len = last_error.size();
}

// Starts the simulation with SUMO's command line `args[0..count]` (args[0] is the program name, ignored).
int sumo_traci_start(const char* const* args, const std::size_t* lens, std::size_t count) {
    return guarded("starting SUMO", [&] {
        std::vector<std::string> command;
        command.reserve(count);
        for (std::size_t i = 0; i < count; ++i) {
            command.emplace_back(args[i], lens[i]);
        }
        libsumo::Simulation::start(command);
    });
}

int sumo_traci_set_speed(const char* id, std::size_t len, double speed) {
    return guarded("setSpeed", [&] { libsumo::Vehicle::setSpeed(id_of(id, len), speed); });
}

int sumo_traci_set_speed_mode(const char* id, std::size_t len, int mode) {
    return guarded("setSpeedMode", [&] { libsumo::Vehicle::setSpeedMode(id_of(id, len), mode); });
}

int sumo_traci_set_lane_change_mode(const char* id, std::size_t len, int mode) {
    return guarded("setLaneChangeMode", [&] { libsumo::Vehicle::setLaneChangeMode(id_of(id, len), mode); });
}

// One simulation step, then its result into the step buffer (see the top of this file).
int sumo_traci_step(const char** data, std::size_t* len) {
    return guarded("simulationStep", [&] {
        libsumo::Simulation::step();
        std::string& out = step_buffer;
        out.clear();
        put_f64(out, libsumo::Simulation::getTime());
        const std::vector<std::string> vehicles = libsumo::Vehicle::getIDList();
        put_u32(out, static_cast<std::uint32_t>(vehicles.size()));
        for (const std::string& id : vehicles) {
            put_string(out, id);
            put_f64(out, libsumo::Vehicle::getSpeed(id));
            put_f64(out, libsumo::Vehicle::getAcceleration(id));
            const libsumo::TraCIPosition position = libsumo::Vehicle::getPosition(id);
            put_f64(out, position.x);
            put_f64(out, position.y);
            put_f64(out, libsumo::Vehicle::getAngle(id));
            put_f64(out, libsumo::Vehicle::getLanePosition(id));
            put_f64(out, libsumo::Vehicle::getCO2Emission(id));
            put_string(out, libsumo::Vehicle::getLaneID(id));
        }
        put_strings(out, libsumo::Simulation::getDepartedIDList());
        put_strings(out, libsumo::Simulation::getArrivedIDList());
        put_strings(out, libsumo::Simulation::getCollidingVehiclesIDList());
        const std::vector<libsumo::TraCICollision> collisions = libsumo::Simulation::getCollisions();
        put_u32(out, static_cast<std::uint32_t>(collisions.size()));
        for (const libsumo::TraCICollision& c : collisions) {
            put_string(out, c.collider);
            put_string(out, c.victim);
            put_string(out, c.colliderType);
            put_string(out, c.victimType);
            put_f64(out, c.colliderSpeed);
            put_f64(out, c.victimSpeed);
            put_string(out, c.type);
            put_string(out, c.lane);
            put_f64(out, c.pos);
        }
        *data = out.data();
        *len = out.size();
    });
}

// Ends the simulation (SUMO writes and closes its outputs, e.g. tripinfo).
// Points this process's descriptor 1 at its stderr and returns a new descriptor (close-on-exec) of what was
// stdout, for a protocol spoken there: whatever SUMO, in this process, prints on stdout then lands in stderr
// instead of inside a frame. -1 (errno set) on failure, with descriptor 1 unchanged.
int sumo_traci_divert_stdout_to_stderr() {
    const int saved = fcntl(1, F_DUPFD_CLOEXEC, 3);
    if (saved < 0) {
        return -1;
    }
    if (dup2(2, 1) < 0) {
        const int error = errno;
        close(saved);
        errno = error;
        return -1;
    }
    return saved;
}

int sumo_traci_close() {
    return guarded("closing SUMO", [] { libsumo::Simulation::close(); });
}

}  // extern "C"
