<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for image-sized samples (neuroloc_ros, docs/node.md "Images that arrive").

  Fast DDS's default shared-memory segment is 512 KiB: a raw 640 x 480 rgb8 Image (921,654 bytes
  on the wire) does not fit, its fragments overrun the segment and a best-effort subscriber loses
  most frames without any counter saying so. This profile gives every participant of a process
  that loads it (FASTRTPS_DEFAULT_PROFILES_FILE for Fast DDS 2.x, as in ROS 2 Jazzy;
  FASTDDS_DEFAULT_PROFILES_FILE for 3.x) a shared-memory transport whose segment holds five
  1920 x 1080 rgb8 frames (6.2 MB each) in flight, that is half a second at 10 Hz, and a UDP transport with
  4 MiB socket buffers as the fallback (between hosts, or where shared memory is unavailable;
  Linux caps them at net.core.rmem_max / wmem_max). Both processes of a same-host transfer need
  it: the publisher writes into its own segment. The launch file, `neuroloc replay`, `neuroloc
  demo`, `neuroloc bench node` and the tests set the variable unless it is already set.

  Only the participant's transports are set: QoS stays ROS's own (RMW_FASTRTPS_USE_QOS_FROM_XML
  is not needed). Images larger than 1920 x 1080 rgb8 (the node accepts up to max_image_pixels,
  16 Mpx) need a larger segment_size, at least three times the largest message.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>neuroloc_shm_images</transport_id>
      <type>SHM</type>
      <!-- 32 MiB: 5 x 1920 x 1080 x 3 bytes plus fragment and discovery overhead. -->
      <segment_size>33554432</segment_size>
      <!-- Buffer descriptors a port queues: a 1080p sample is ~95 UDP-sized fragments. -->
      <port_queue_capacity>1024</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>neuroloc_udp_images</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="neuroloc_images" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>neuroloc_shm_images</transport_id>
        <transport_id>neuroloc_udp_images</transport_id>
      </userTransports>
    </rtps>
  </participant>
</profiles>
